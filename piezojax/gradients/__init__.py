"""How a gradient of a simulation is computed: reverse mode (with rematerialisation and
checkpointing) or forward sensitivities, chosen by an argument (``strategy``: ``Reverse``,
``ForwardSensitivity``, ``Auto``). Physics code never reads it."""

from piezojax.gradients.strategy import Auto, ForwardSensitivity, Reverse

__all__ = ["Auto", "ForwardSensitivity", "Reverse"]
