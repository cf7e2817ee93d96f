"""A scan of one Flax module over an axis, its variables shared read-only by every step.

DS-PMNet's matcher loops over the source views and its tiled matcher over row windows, and both
models' feature pyramid loops over the views, with the same variables in every step. ``nn.scan`` does
that, but it traces its body twice (once to find what depends on the broadcast variables only,
then for ``jax.lax.scan``), and a scan nested in a scan four times: for DS-PMNet's tiled
finest matcher that was most of the Python time of a 1600x1200 forward's trace.
:func:`shared_variable_scan` keeps ``nn.scan`` where variables are created (``init``, so the
variable tree is unchanged) and otherwise runs ``jax.lax.scan`` over the module's ``apply``
with the variables read from the caller's scope: one trace, the same function.
"""

from __future__ import annotations

import flax.linen as nn
import jax


def shared_variable_scan(parent: nn.Module, module: type[nn.Module], name: str, carry, xs, *consts,
                         **module_fields):
    """``module(**module_fields)(carry, x, *consts) -> (carry, y)`` scanned over axis 0 of ``xs``.

    Args:
      parent: the module whose compact method calls this; the scanned module is its child
        ``name``, with the same variables (``<parent>/<name>/...``) as ``nn.scan`` gives.
      module: the body's module class, called as ``(carry, x, *consts)``.
      name: the child's name.
      carry: the initial carry (a pytree).
      xs: a pytree scanned over its leading axis.
      *consts: arguments every step reads whole (``nn.broadcast``).
      **module_fields: the module's fields.

    Returns ``(carry, ys)``, ``ys`` stacked on axis 0. The variables are read-only: a body that
    updates a collection (training-mode BatchNorm) needs ``nn.scan`` with ``variable_carry``.
    """
    if parent.is_initializing():
        scan = nn.scan(module, variable_broadcast=("params", "batch_stats"), split_rngs={"params": False},
                       in_axes=(0,) + (nn.broadcast,) * len(consts), out_axes=0)
        return scan(**module_fields, name=name)(carry, xs, *consts)
    variables = {collection: tree[name] for collection, tree in parent.variables.items() if name in tree}
    body = module(**module_fields, parent=None)  # unbound: applied with the caller's variables

    def step(c, x):
        return body.apply(variables, c, x, *consts)

    return jax.lax.scan(step, carry, xs)
