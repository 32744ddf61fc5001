"""``python -m sand_jax.data.synthetic``: the program is :mod:`sand_jax.data.synthetic.cli`."""

from sand_jax.data.synthetic.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
