"""Figures: one module per job. matplotlib is imported only here."""

import threading

#: Held while a figure is warmed up in a background thread (``render.warm_up``, started by the
#: CLI before matplotlib is even imported): matplotlib's font objects are not safe to share
#: between threads drawing at once, so ``render.new_figure`` waits for it.
WARMING = threading.Lock()
