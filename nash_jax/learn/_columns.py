"""An MLP applied to many inputs at once, one column per input (feature-major).

`jax.vmap(net)(z)` of an `eqx.nn.MLP` over `S` inputs makes every layer a `(S, in) x (in,
out)` product with the samples on the major axis; with layers 16 wide, XLA:CPU does those
and the `tanh` between them markedly more slowly than the same products laid out
`(out, in) x (in, S)`, where the samples run along the minor axis (docs/LEARNING.md,
"Every sample at once"). `mlp_columns` computes the same outputs in that layout; the models'
training losses and validation errors use it, and their per-point methods keep the MLP's
own `__call__`.
"""

import equinox as eqx
from jaxtyping import Array, Float


def mlp_columns(net: eqx.nn.MLP, z: Float[Array, "inputs samples"]) -> Float[Array, "outputs samples"]:
    """`jax.vmap(net)(z.T).T`, computed column-wise.

    **Arguments:**
    - `net`: an `eqx.nn.MLP` with elementwise activations (as the models build) and a
      vector input and output.
    - `z`: `(in_size, S)`, one input per column.

    **Returns:** `(out_size, S)`, one output per column.
    """
    h = z
    for layer in net.layers[:-1]:
        h = net.activation(layer.weight @ h + layer.bias[:, None])
    last = net.layers[-1]
    return net.final_activation(last.weight @ h + last.bias[:, None])
