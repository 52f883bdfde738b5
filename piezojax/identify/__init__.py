"""System identification: a generic engine that knows nothing of the physics, records, the
models built on piezojax.models, and model comparison."""
