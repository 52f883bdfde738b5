"""The closed loop in time: settings, the init/step pair of each loop mode, the one scan driver,
metrics and diagnostics (SPEC §5–6)."""
