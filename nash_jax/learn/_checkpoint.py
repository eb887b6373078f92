"""Model checkpoints: one file, a JSON header line then `eqx.tree_serialise_leaves` bytes.

The header names the format, the model kind, the stack size, the constructor arguments,
the game constants the model holds, every array leaf's shape and dtype, the normalisation
(readable copy), the payload's length and SHA-256, and caller metadata (e.g. the training
data's hash, the training history). `load_models` rebuilds a template of the same kind
and shapes and refuses, with a `ValueError` naming the problem, a file that is not a
checkpoint, of another kind or shape, for another game, truncated or corrupted.
"""

import hashlib
import io
import json
import os
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from .._game import AbstractGame
from .._io import atomic_write, game_metadata
from ._models import AbstractPolicyModel, CostateNetwork, ValueNetwork, make_models, model_class, model_count, unstack_models

FORMAT = "nash_jax.policy_models/1"


def _static_config(model: AbstractPolicyModel) -> dict:
    if isinstance(model, ValueNetwork):
        return dict(width=model.mu.width_size, depth=model.mu.depth, player_states=model.player_states,
                    gate_edge=model.gate_edge, gate_sharpness=model.gate_sharpness)  # fmt: skip
    if isinstance(model, CostateNetwork):
        return dict(width=model.net.width_size, depth=model.net.depth, player_states=model.player_states,
                    alpha=model.alpha, horizon=model.horizon, costate_scale=model.costate_scale)  # fmt: skip
    raise ValueError(f"save_models: unsupported model type {type(model).__name__}")


def _plain(value):
    return json.loads(json.dumps(value, default=lambda o: np.asarray(o).tolist()))


def _leaves(models) -> list:
    flat = jax.tree_util.tree_flatten_with_path(eqx.filter(models, eqx.is_array))[0]
    return [[jax.tree_util.keystr(path), list(np.shape(a)), str(np.asarray(a).dtype)] for path, a in flat]


def _normalisation(models) -> dict:
    out = {}
    for name in ("input_norm", "value_norm", "structure_norm"):
        norm = getattr(models, name, None)
        if norm is not None:
            out[name] = {"offset": np.asarray(norm.offset).tolist(), "scale": np.asarray(norm.scale).tolist()}
    return out


def save_models(path: str | os.PathLike, models: AbstractPolicyModel, *, metadata: dict | None = None) -> None:
    """Write `models` (one model or a stack) to `path` atomically (module docstring).

    **Arguments:**
    - `path`: the file to write (its directory must exist).
    - `models`: a `ValueNetwork` / `CostateNetwork` or a stack of them.
    - `metadata`: JSON-able extra information stored in the header under `metadata`.
    """
    if not isinstance(models, AbstractPolicyModel):
        raise ValueError(f"save_models: expected a policy model, got {type(models).__name__}")
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, models)
    payload = buffer.getvalue()
    header = {
        "format": FORMAT,
        "kind": models.kind,
        "count": model_count(models),
        "config": _static_config(models),
        "leaves": _leaves(models),
        "normalisation": _normalisation(models),
        "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
        "metadata": _plain(metadata or {}),
    }
    data = json.dumps(_plain(header)).encode() + b"\n" + payload
    atomic_write(Path(path), data)


def read_header(path: str | os.PathLike) -> tuple[dict, bytes]:
    """The header and the payload bytes of a checkpoint file.

    **Raises:** `FileNotFoundError`; `ValueError` if it is not a checkpoint of this format.
    """
    path = Path(path)
    raw = path.read_bytes()
    line, sep, payload = raw.partition(b"\n")
    try:
        header = json.loads(line.decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        header = None
    if not sep or not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{path}: not a nash_jax model checkpoint (expected a {FORMAT!r} header line)")
    return header, payload


def load_models(
    path: str | os.PathLike,
    *,
    kind: str | None = None,
    game: AbstractGame | None = None,
) -> tuple[AbstractPolicyModel, dict]:
    """Read a checkpoint written by `save_models`.

    **Arguments:**
    - `path`: the file.
    - `kind`: the expected model kind (`"value"`, `"costate"`), or `None` for any.
    - `game`: the game the models are for; it must be the game they were trained on
      where the checkpoint's metadata records it (`metadata["game"]`, as
      `nash_jax._io.game_metadata` writes it; `nash-jax train` does), and its constants
      must match the checkpoint's. Default: the recorded game, else
      `nash_jax.intersection()` with the checkpoint's number of players.

    **Returns:** `(models, header)`: the model or stack as saved, and the header dict.

    **Raises:** `FileNotFoundError`; `ValueError` for a file that is not a checkpoint, a
    different kind, game (recorded or implied by the constants) or leaf shapes, or a
    truncated or corrupted payload.
    """
    path = Path(path)
    header, payload = read_header(path)
    saved_kind = header.get("kind")
    model_class(saved_kind)  # raises for an unknown kind
    if kind is not None and saved_kind != kind:
        raise ValueError(f"{path}: holds {saved_kind!r} models, expected {kind!r}")
    if len(payload) != header.get("payload_bytes") or hashlib.sha256(payload).hexdigest() != header.get("payload_sha256"):
        raise ValueError(
            f"{path}: the checkpoint is corrupted or truncated (payload of {len(payload)} bytes does not match "
            f"the header's length {header.get('payload_bytes')} and SHA-256)"
        )
    try:
        template = _template(path, header, game)
    except (KeyError, TypeError, AttributeError, IndexError) as e:  # the header is not hashed
        raise ValueError(f"{path}: the checkpoint's header is damaged ({e!r})") from None
    try:
        models = eqx.tree_deserialise_leaves(io.BytesIO(payload), template)
    except Exception as e:  # a payload whose hash matched but does not parse: a writer bug
        raise ValueError(f"{path}: the checkpoint's payload does not parse ({e})") from None
    return models, header


def _template(path: Path, header: dict, game: AbstractGame | None) -> AbstractPolicyModel:
    """A model (stack) of the checkpoint's kind, shapes and game to deserialise into;
    `ValueError` where the game or the architecture differs from the header's."""
    saved_kind = header["kind"]
    config = header["config"]
    trained_on = header.get("metadata", {}).get("game")
    if game is None:
        from ..games._intersection import intersection, intersection_from_params

        if isinstance(trained_on, dict) and trained_on.get("class") == "IntersectionGame":
            game = intersection_from_params(trained_on["params"])
        else:
            game = intersection(len(config["player_states"]))
    elif isinstance(trained_on, dict):
        given = _plain(game_metadata(game))
        differ = [
            f"{k}: trained on {trained_on.get('params', {}).get(k)!r}, given {v!r}"
            for k, v in given["params"].items()
            if trained_on.get("params", {}).get(k) != v
        ]
        if trained_on.get("class") != given["class"]:
            differ.insert(0, f"class: trained on {trained_on.get('class')!r}, given {given['class']!r}")
        if differ:
            raise ValueError(f"{path}: the models were trained on another game ({'; '.join(differ)})")
    count = header.get("count")
    keys = jax.random.split(jax.random.key(0), 1 if count is None else count)
    template = make_models(saved_kind, game, None, keys, width=config["width"], depth=config["depth"])
    if count is None:
        template = unstack_models(template)[0]
    expected = _plain(_static_config(template))
    differ = [f"{k}: checkpoint {config.get(k)!r}, expected {v!r}" for k, v in expected.items() if config.get(k) != v]
    if differ:
        raise ValueError(f"{path}: the models were built for another game or architecture ({'; '.join(differ)})")
    if header.get("leaves") != _leaves(template):
        raise ValueError(
            f"{path}: the checkpoint's array shapes do not match a {saved_kind!r} model stack of "
            f"{count} with width {config['width']} and depth {config['depth']}"
        )
    return template
