name: m8_nut
description: ISO 4032 hex nut M8, black oxide steel
dimensions_mm: {shape: hex_nut, across_flats: 13.0, thickness: 6.5, hole_diameter: 8.0}
rgba: [0.22, 0.22, 0.24, 1.0]
metallic: 0.5
