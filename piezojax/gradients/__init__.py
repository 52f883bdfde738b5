"""How a gradient of a simulation is computed: reverse mode (with rematerialisation and
checkpointing) or forward sensitivities, chosen by an argument. Physics code never reads it."""
