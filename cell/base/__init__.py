"""The base layer: HAL protocols and data types, device lifecycle, errors, geometry, clock, part
models and config models. It imports nothing else of the project."""
