name: spacer_8x6
description: Round nylon spacer, 8 mm outer diameter × 6 mm, 4.3 mm bore
dimensions_mm: {shape: spacer, outer_diameter: 8.0, inner_diameter: 4.3, length: 6.0}
density_kg_m3: 1150
rgba: [0.92, 0.92, 0.88, 1.0]
metallic: 0.1
