"""Private: compiler-specific machinery (fusion barriers and their rules, XLA:CPU flags) and
every import of JAX internals. See docs/design.md for the tested JAX range."""
