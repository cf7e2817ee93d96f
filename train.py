"""Train DS-PMNet: ``python train.py --config configs/synthetic_cpu.py --workdir DIR [key=value ...]``
(see ds_pmnet_jax/train.py; ``python train.py --help``)."""

import sys

from ds_pmnet_jax.train import main

if __name__ == "__main__":
    sys.exit(main())
