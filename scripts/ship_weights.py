"""Copy a training checkpoint into the package as a shipped checkpoint (``pretrained:NAME``).

    python scripts/ship_weights.py runs/hololens_full ds_pmnet --step 900 \\
        --num-views 5 [--height H --width W] [--fusion dtu]

Writes ``ds_pmnet_jax/pretrained/NAME/``: ``model_config.json``, ``variables.npz`` (float32
params and BatchNorm statistics, compressed: no optimiser state) and ``eval_config.json``
(the evaluation defaults the weights were measured with, so ``evaluate.py --checkpoint
pretrained:NAME`` needs no ``--config``).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ds_pmnet_jax import checkpoints  # noqa: E402
from ds_pmnet_jax.evaluate import EvalConfig  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a training workdir or an export")
    parser.add_argument("name", help="the pretrained:NAME to write")
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument("--num-views", type=int, default=5)
    parser.add_argument("--height", type=int, default=None)
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--fusion", default="dtu")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    variables, model_config = checkpoints.load_variables(args.checkpoint, step=args.step)
    eval_config = EvalConfig(model=model_config, num_views=args.num_views, height=args.height, width=args.width,
                             fusion=args.fusion)
    out = checkpoints.save_variables(checkpoints.PRETRAINED_DIR / args.name, variables, model_config, npz=True,
                                     eval_config=eval_config, overwrite=args.overwrite)
    size = (out / checkpoints.VARIABLES_NPZ).stat().st_size
    print(f"wrote {out} ({size / 1e6:.2f} MB); evaluate with --checkpoint pretrained:{args.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
