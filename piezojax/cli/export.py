"""``piezojax export CONFIG.toml --out DIR [--precision float64|float32] [--force]``: the digital
controller of a held sampled configuration as dependency-free C99 (``piezojax.export``).

Writes ``DIR/piezo_controller.h`` and ``DIR/piezo_controller.c`` (generated from the jaxpr of
``sim.digital.controller_step``), ``DIR/test_vectors.csv`` and ``DIR/check.c`` (the replay),
``DIR/README.md`` (how to build it, the API), ``DIR/qemu_startup.c`` and ``DIR/qemu_mps2.ld``
(to run the replay on QEMU's Cortex-M4F board), ``DIR/export.json`` (the configuration's
sha256, precision, flops per step, state size, versions) and ``DIR/config.toml`` (the input,
verbatim).
"""

from __future__ import annotations

import argparse
import hashlib
import time

import jax

from piezojax.cli.common import (
    CONFIG,
    EXIT_OK,
    FORCE,
    OUT,
    arg,
    config_folder,
    copy_config,
    output_dir,
    read_raw,
    subcommand,
    timings,
)
from piezojax.io import write_json, write_text

PRECISION = arg("--precision", choices=("float64", "float32"), default="float64",
                help="the C type of piezo_real: float64 = double (default), float32 = float "
                "(a single-precision FPU such as the Cortex-M4F's)")  # fmt: skip


@subcommand("export", "generate the digital controller as C99, with test vectors", CONFIG, OUT,
            PRECISION, FORCE)  # fmt: skip
def run_export(args: argparse.Namespace) -> int:
    """Generate the digital controller of CONFIG.toml (mode = "sampled" with measurement =
    "held"; typically a tuned.toml) as dependency-free C99 and write into DIR:
    piezo_controller.h and piezo_controller.c (from the jaxpr of the simulator's controller
    step), test_vectors.csv and check.c (replays them on any target), README.md (how to build
    it for the host and a Cortex-M4F, the API), qemu_startup.c and qemu_mps2.ld (the replay on
    QEMU's Cortex-M4F board), export.json and config.toml (verbatim)."""
    from piezojax.config.simulation import parse_config
    from piezojax.export.controller import check_exportable, export_controller

    clock = timings(args)
    with clock.phase("parse"):
        if not jax.config.jax_enable_x64:  # the tolerances are derived in float64, whatever dtype
            jax.config.update("jax_enable_x64", True)
        raw, source = read_raw(args.config)
        config = parse_config(raw, config_folder(args.config))
        check_exportable(config)
        staged = output_dir(args, args.config)
    start = time.perf_counter()
    with clock.phase("compute"):
        exp = export_controller(config, args.precision, config_path=str(args.config),
                                config_sha256=hashlib.sha256(source).hexdigest())  # fmt: skip
    out = staged.path
    with clock.phase("write"):
        for name, text in exp.files.items():
            write_text(out / name, text)
        copy_config(out, source)
    write_json(out / "export.json", dict(exp.info, run=clock.record(dict(exp.info.get("run", {})))))
    out = staged.commit()
    wall = time.perf_counter() - start
    c, vec = exp.controller, exp.info["test_vectors"]
    print(f"exported the {exp.info['law']} controller of {args.config} ({c.real}, Ts = "
          f"{exp.info['Ts']:g} s, {exp.info['substeps']} {exp.info['method']} substeps) in "
          f"{wall:.2f} s")  # fmt: skip
    print(f"  {c.flops} flops per step, state {c.state_bytes} bytes, {vec['rows']} test vectors "
          f"(t = 0 ... {vec['t_end']:g} s)")  # fmt: skip
    print(f"  wrote {', '.join(exp.files)}, export.json and config.toml to {out}")
    return EXIT_OK
