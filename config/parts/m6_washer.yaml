name: m6_washer
description: ISO 7089 flat washer M6 (12 mm outer diameter), steel
dimensions_mm: {shape: washer, outer_diameter: 12.0, inner_diameter: 6.4, thickness: 1.6}
rgba: [0.80, 0.80, 0.82, 1.0]
metallic: 0.9
