name: m6_nut
description: ISO 4032 hex nut M6, stainless steel
dimensions_mm: {shape: hex_nut, across_flats: 10.0, thickness: 5.0, hole_diameter: 6.0}
rgba: [0.70, 0.71, 0.73, 1.0]
metallic: 0.95
