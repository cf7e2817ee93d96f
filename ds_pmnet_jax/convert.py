"""Convert an official PatchmatchNet PyTorch checkpoint into our Orbax export, without torch.

Usage::

    python -m ds_pmnet_jax.convert ../shared/reference/patchmatchnet/model_000007.ckpt ckpt/pmnet_paper \\
        [--config configs/patchmatchnet_dtu_eval.py] [model.official_sampling=True ...] [--overwrite]

Input: a ``torch.save`` file in either format (legacy pickle such as ``model_000007.ckpt`` or
zip such as ``params_000007.ckpt``), read by :mod:`ds_pmnet_jax.torch_ckpt`; the state dict is
the top-level ``state_dict``/``model`` entry or the top level itself, ``module.`` prefixes
stripped. An ``.npz`` of the state dict (numpy arrays by key) is accepted too.

The model config is the config file's ``model`` section (or the config itself when it is a model
config); default ``PatchmatchNetConfig()``, the paper's DTU settings. Keys are mapped with
:func:`ds_pmnet_jax.models.patchmatchnet.params_from_state_dict`; unknown, missing or mis-shaped
keys abort with a ``ValueError`` listing every one of them. The HEAD checkpoint
(``params_000007.ckpt``, 242 keys) is such a case: its architecture has pixel-wise view-weight
nets in stages 2 and 1 and a stage-1 propagation conv, which the paper-version port does not
represent, so it fails with those keys listed.

Output: the export layout of :mod:`ds_pmnet_jax.checkpoints` (``model_config.json`` and
``variables/``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys

import jax
import numpy as np

from ds_pmnet_jax import checkpoints
from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax.data import io
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig, params_from_state_dict
from ds_pmnet_jax.torch_ckpt import load_state_dict

__all__ = ["read_state_dict", "model_config_from", "convert", "count_parameters", "main"]


def read_state_dict(path) -> dict[str, np.ndarray]:
    """The model state dict of a torch checkpoint (either format) or of a ``.npz``.

    Raises:
      ValueError: naming the file, when it is missing, damaged or holds no state dict.
    """
    path = pathlib.Path(path)
    if path.suffix == ".npz":
        if path.is_dir():
            raise ValueError(f"{path}: a folder, not a .npz file")
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        try:
            with np.load(path, allow_pickle=False) as f:
                sd = {k: f[k] for k in f.files}
        except Exception as e:  # zipfile/np errors of a damaged archive
            raise ValueError(f"{path}: cannot read the .npz state dict ({type(e).__name__}: {e})") from e
        return {k[len("module."):] if k.startswith("module.") else k: v for k, v in sd.items()}
    return load_state_dict(path)


def model_config_from(cfg) -> PatchmatchNetConfig:
    """The model config inside a loaded config (its ``model`` section, or itself)."""
    model = getattr(cfg, "model", cfg)
    if not isinstance(model, PatchmatchNetConfig):
        raise ValueError(
            f"the converter maps PatchmatchNet checkpoints; the config's model is a {type(model).__name__}"
        )
    return model


def count_parameters(variables: dict) -> int:
    """Learnable values in ``variables["params"]`` (BatchNorm scale/bias included, statistics not)."""
    return sum(int(np.size(a)) for a in jax.tree_util.tree_leaves(variables["params"]))


def convert(ckpt, out, model_config: PatchmatchNetConfig = PatchmatchNetConfig(), *, overwrite: bool = False) -> dict:
    """Read ``ckpt``, map it onto ``model_config`` and write the export ``out``.

    Returns:
      ``{"variables": ..., "num_parameters": int, "num_keys": int, "out": Path}``.

    Raises:
      ValueError: an unreadable checkpoint (naming the file) or keys that do not match the model
        (listing every unknown, missing and mis-shaped key).
    """
    if (pathlib.Path(out) / checkpoints.VARIABLES_DIR).exists() and not overwrite:
        raise ValueError(f"{os.fspath(out)}: a checkpoint is already there (pass --overwrite to replace it)")
    state_dict = read_state_dict(ckpt)
    try:
        variables = params_from_state_dict(state_dict, model_config)
    except ValueError as e:
        raise ValueError(f"{os.fspath(ckpt)} ({len(state_dict)} keys): {e}") from e
    path = checkpoints.save_variables(out, variables, model_config, overwrite=overwrite)
    return {"variables": variables, "num_parameters": count_parameters(variables),
            "num_keys": len(state_dict), "out": path}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ds_pmnet_jax.convert", description=__doc__.split("\n")[0])
    parser.add_argument("ckpt", help="PyTorch checkpoint (legacy or zip) or .npz state dict")
    parser.add_argument("out", help="export folder to write (model_config.json + variables/)")
    parser.add_argument("--config", default=None, help="config file whose model section describes the net")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing export")
    parser.add_argument("overrides", nargs="*", help="config overrides, dotted.path=value")
    args = parser.parse_args(argv)
    try:
        io.check_output_folder(args.out, "output folder")
        if args.config is not None:
            model_config = model_config_from(config_lib.load_config(args.config, args.overrides))
        else:
            # Overrides address the model config itself here.
            model_config = config_lib.apply_overrides(PatchmatchNetConfig(),
                                                      [i.removeprefix("model.") for i in args.overrides])
        result = convert(args.ckpt, args.out, model_config, overwrite=args.overwrite)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{args.ckpt}: {result['num_keys']} keys -> {result['num_parameters']:,} parameters; "
          f"wrote {result['out']} ({type(model_config).__name__}: "
          f"{dataclasses.asdict(model_config)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
