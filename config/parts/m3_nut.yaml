name: m3_nut
description: ISO 4032 hex nut M3, zinc-plated steel
dimensions_mm: {shape: hex_nut, across_flats: 5.5, thickness: 2.4, hole_diameter: 3.0}
rgba: [0.78, 0.78, 0.80, 1.0]
metallic: 0.9
