name: m4x12_bolt
description: ISO 4017 hex bolt M4 × 12, zinc-plated steel
dimensions_mm: {shape: bolt, head_across_flats: 7.0, head_height: 2.8, shank_diameter: 4.0, length: 12.0}
rgba: [0.75, 0.76, 0.70, 1.0]
metallic: 0.85
