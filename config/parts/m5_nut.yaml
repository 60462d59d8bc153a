name: m5_nut
description: ISO 4032 hex nut M5, zinc-plated steel
dimensions_mm: {shape: hex_nut, across_flats: 8.0, thickness: 4.0, hole_diameter: 5.0}
rgba: [0.74, 0.75, 0.78, 1.0]
metallic: 0.9
