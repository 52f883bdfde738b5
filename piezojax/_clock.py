"""When ``import piezojax`` started (``time.time()`` seconds): the origin of ``run.timings``'s
``import`` phase (``piezojax.cli.timing``). Imported first by the package."""

import time

STARTED = time.time()
