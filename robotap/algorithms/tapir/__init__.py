"""TAPIR and BootsTAPIR (offline and causal) as pure JAX functions, and their checkpoint loader.

Modules: `config` (variant flags), `parameters` (the checkpoint's parameter tree), `layers`,
`backbone` (ResNet, extra convs, feature grids), `sampling` (grid interpolation, local
correlations), `cost_volume` (initial estimate), `refinement` (PIPs mixer, causal state),
`resolutions`, `model` (offline pass, online step), `visibility`, `checkpoint` (the one module
that reads files) and `fixture_weights` (the deterministic test weights).
"""
