name: pin_4x16
description: ISO 8734 hardened dowel pin 4 × 16 mm
dimensions_mm: {shape: pin, diameter: 4.0, length: 16.0}
rgba: [0.60, 0.62, 0.66, 1.0]
metallic: 0.95
