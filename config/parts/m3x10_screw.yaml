name: m3x10_screw
description: ISO 1207 slotted cheese-head screw M3 × 10, brass
dimensions_mm: {shape: screw, head_diameter: 5.5, head_height: 2.0, shank_diameter: 3.0, length: 10.0}
density_kg_m3: 8500
rgba: [0.85, 0.68, 0.30, 1.0]
metallic: 0.8
