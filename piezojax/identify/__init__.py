"""System identification: a generic output-error engine that knows nothing of the physics
(``model``, ``records``, ``simulate``, ``problem``, ``lm``, ``statistics``, ``engine``), the
models it fits, built on the laws of ``piezojax.models`` (``models``, ``hysteresis``, and
``loop_form``, the pieces they share), and model comparison (``compare``)."""
