"""Train DS-PMNet: ``python train.py --config configs/synthetic_cpu.py --workdir DIR [key=value ...]``
(see ds_pmnet_jax/train.py; ``python train.py --help``)."""

import sys

from ds_pmnet_jax import huge_pages

if __name__ == "__main__":
    huge_pages.restart()  # first, before JAX is imported: glibc reads the tunable at process start
    from ds_pmnet_jax.train import main

    sys.exit(main())
