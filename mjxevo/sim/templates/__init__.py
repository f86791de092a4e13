"""The template machinery that MJX and MuJoCo Warp share: many bodies written into one model.

- `template`: the template tree (the union of bodies' module trees) and a body's embedding in it;
- `template_host`: a template's host side (models, rows of per-body values, growth);
- `writer`: writing a body's values into a template's rows; `body_arrays`: a body's arrays;
- `derive`: the derived constants (what mj_setConst computes) on the device (JAX);
- `collision_pairs`: the geom pairs MJX collides, enumerated on the host.

Nothing here is imported by ``import mjxevo.sim``: `derive` loads JAX, the rest MuJoCo.
"""
