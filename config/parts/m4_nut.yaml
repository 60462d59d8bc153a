name: m4_nut
description: ISO 4032 hex nut M4, zinc-plated steel
dimensions_mm: {shape: hex_nut, across_flats: 7.0, thickness: 3.2, hole_diameter: 4.0}
rgba: [0.76, 0.77, 0.80, 1.0]
metallic: 0.9
