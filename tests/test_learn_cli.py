"""`nash-jax train` and `nash-jax evaluate` (docs/LEARNING.md). The dataset is crafted
(`synthetic_split`) and handed to the CLI through a patched `nash_jax.load_dataset`; its
manifest names the game as `generate_dataset` records it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_learn_models import TIMES, synthetic_split

import nash_jax
from nash_jax import cli
from nash_jax._io import game_metadata
from nash_jax.data import Dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    game = nash_jax.intersection()
    root = tmp_path_factory.mktemp("data")
    manifest = {"format": "nash_jax.dataset/1", "config": {"game": json.loads(json.dumps(game_metadata(game)))}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    splits = {
        "train": synthetic_split(game, 16, seed=0),
        "validation": synthetic_split(game, 4, seed=1),
        "test": synthetic_split(game, 6, seed=2, late=0),
    }
    return root, Dataset(root, manifest, TIMES, splits)


@pytest.fixture
def patched(dataset, monkeypatch):
    root, ds = dataset

    def load(path, game=None, **kwargs):
        from pathlib import Path

        if Path(path) != root:
            raise FileNotFoundError(f"no dataset at {path}")
        assert game is not None and float(game.alpha) == ds.manifest["config"]["game"]["params"]["alpha"]
        return ds

    monkeypatch.setattr(nash_jax, "load_dataset", load)
    return root


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    root, ds = dataset
    out = tmp_path_factory.mktemp("models")
    mp = pytest.MonkeyPatch()
    mp.setattr(nash_jax, "load_dataset", lambda path, game=None, **k: ds)
    try:
        code = cli.main(["train", "--data", str(root), "--model", "value", "--n-train", "5", "--runs", "2",
                         "--out", str(out), "--max-epochs", "30", "--no-progress"])  # fmt: skip
    finally:
        mp.undo()
    return code, out


def test_train_writes_models_history_and_summary(trained) -> None:
    code, out = trained
    assert code == 0
    summary = json.loads((out / "train.json").read_text())
    assert summary["kind"] == "value" and summary["runs"] == 2
    assert [r["epochs"] for r in summary["per_run"]] == [30, 30]
    assert all(len(s) == 5 for s in summary["data"]["subsets"])
    assert summary["data"]["subsets"][0] != summary["data"]["subsets"][1]
    with np.load(out / "history.npz") as h:
        assert h["validation"].shape == (2, 30) and np.all(np.isfinite(h["validation"]))
    models, header = nash_jax.learn.load_models(out / "models.eqx", kind="value")
    assert header["count"] == 2 and header["metadata"]["options"]["max_epochs"] == 30


def test_evaluate_writes_json_and_figure(trained, patched, capsys) -> None:
    _, out = trained
    assert cli.main(["evaluate", "--model", str(out), "--data", str(patched)]) == 0
    report = json.loads((out / "evaluation.json").read_text())
    assert report["count"] == 2 and report["n_states"] == 6 and len(report["collision_percent"]) == 2
    assert np.asarray(report["costate_mse"]["per_model"]).shape == (2, 2, 2)
    assert all(0.0 <= p <= 100.0 for p in report["collision_percent"])
    assert all(np.isfinite(report["min_gap_median_m"])) and report["kind"] == "value"
    assert (out / "evaluation.png").stat().st_size > 1000
    assert "collision %" in capsys.readouterr().out


def test_evaluate_with_the_solver_in_the_loop(trained, patched, tmp_path, capsys) -> None:
    _, out = trained
    dest = tmp_path / "evaluation"
    argv = ["evaluate", "--model", str(out), "--data", str(patched), "--out", str(dest), "--dt", "0.3"]
    assert cli.main([*argv, "--solver-in-the-loop"]) == 0
    loop = json.loads((dest / "evaluation.json").read_text())["solver_in_the_loop"]
    assert loop["re_solves"] == 6 * 10 and loop["re_solves_converged"] == 60
    assert loop["collision_percent"] in [100.0 * k / 6 for k in range(7)]
    assert "solver in the loop: collision %" in capsys.readouterr().out
    assert cli.main(argv) == 0
    assert "solver_in_the_loop" not in json.loads((dest / "evaluation.json").read_text())


def test_bad_input_exits_2(trained, patched, tmp_path, capsys) -> None:
    _, out = trained
    assert cli.main(["train", "--help"]) == 0 and cli.main(["evaluate", "--help"]) == 0
    capsys.readouterr()
    base = ["train", "--data", str(patched), "--model", "value", "--out", str(tmp_path / "m")]
    assert cli.main(base + ["--n-train", "99"]) == 2
    assert "--n-train must be <= the train split's 16" in capsys.readouterr().err
    assert cli.main(["train", "--data", str(tmp_path), "--model", "value", "--n-train", "2", "--out", str(tmp_path)]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert cli.main(base + ["--n-train", "2", "--model", "policy"]) == 2
    assert cli.main(["evaluate", "--model", str(tmp_path), "--data", str(patched)]) == 2
    assert "no models.eqx" in capsys.readouterr().err
    broken = tmp_path / "models.eqx"
    raw = (out / "models.eqx").read_bytes()
    broken.write_bytes(raw[:-10])
    assert cli.main(["evaluate", "--model", str(broken), "--data", str(patched)]) == 2
    assert "corrupted or truncated" in capsys.readouterr().err
    assert cli.main(["evaluate", "--model", str(out), "--data", str(patched), "--split", "nope"]) == 2
    assert "no split 'nope'" in capsys.readouterr().err


TRAIN = ["--model", "value", "--n-train", "5", "--runs", "2", "--max-epochs", "30", "--no-progress"]


def _payload(path):
    return path.read_bytes().partition(b"\n")[2]


def test_a_killed_train_resumes_to_the_same_models(trained, patched, tmp_path, monkeypatch) -> None:
    """`nash-jax train` killed after its second chunk, then rerun: it resumes from the
    saved state and writes the models and curves of the uninterrupted run (the
    `trained` fixture: the same arguments, one chunk per 5 epochs here, the same 30)."""
    from nash_jax.cli import _learn as learn_cli
    from nash_jax.learn import _train

    uninterrupted = tmp_path / "a"
    argv = ["train", "--data", str(patched), *TRAIN, "--chunk-epochs", "5"]
    assert cli.main([*argv, "--out", str(uninterrupted)]) == 0
    out = tmp_path / "b"
    monkeypatch.setattr(learn_cli, "CHECKPOINT_SECONDS", 0.0)
    chunk, calls = _train._chunk_many, []

    def killed_on_the_third(*a):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # stands for the kill
        return chunk(*a)

    monkeypatch.setattr(_train, "_chunk_many", killed_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        cli.main([*argv, "--out", str(out)])
    assert (out / learn_cli.PROGRESS_FILE).is_file() and not (out / "models.eqx").exists()
    calls.clear()
    monkeypatch.setattr(_train, "_chunk_many", lambda *a: calls.append(1) or chunk(*a))
    assert cli.main([*argv, "--out", str(out)]) == 0
    assert len(calls) == 4  # chunks 3-6 of 6
    assert _payload(out / "models.eqx") == _payload(uninterrupted / "models.eqx")
    with np.load(out / "history.npz") as h, np.load(uninterrupted / "history.npz") as g:
        for key in g.files:
            np.testing.assert_array_equal(h[key], g[key])
    assert not (out / learn_cli.PROGRESS_FILE).exists()


def test_evaluate_refuses_models_of_another_game_or_summary(trained, patched, tmp_path, capsys) -> None:
    import shutil

    import jax

    from nash_jax._io import game_metadata
    from nash_jax.learn import _checkpoint, _models

    other = nash_jax.intersection(theta=1.0, gamma=4.0)
    for kind in ("costate", "value"):
        models = _models.make_models(kind, other, None, jax.random.split(jax.random.key(0), 2))
        path = tmp_path / f"{kind}.eqx"
        _checkpoint.save_models(path, models, metadata={"game": game_metadata(other)})
        assert cli.main(["evaluate", "--model", str(path), "--data", str(patched)]) == 2
        err = capsys.readouterr().err
        assert "trained on another game" in err and "gamma" in err and "theta" in err
        assert not (tmp_path / "evaluation.json").exists()
    _, out = trained
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    summary = json.loads((copy / "train.json").read_text())
    (copy / "train.json").write_text(json.dumps({**summary, "kind": "costate"}))
    assert cli.main(["evaluate", "--model", str(copy), "--data", str(patched)]) == 2
    assert "not from one training" in capsys.readouterr().err


def test_retraining_removes_the_previous_models_evaluation(trained, patched, tmp_path) -> None:
    out = tmp_path / "m"
    argv = ["train", "--data", str(patched), *TRAIN, "--out", str(out)]
    assert cli.main(argv) == 0
    assert cli.main(["evaluate", "--model", str(out), "--data", str(patched)]) == 0
    assert (out / "evaluation.json").is_file() and (out / "evaluation.png").is_file()
    assert cli.main([*argv[:-1], str(out), "--seed", "1"]) == 0
    assert not (out / "evaluation.json").exists() and not (out / "evaluation.png").exists()


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_unwritable_outputs_are_refused_before_any_work(command, trained, patched, tmp_path, monkeypatch, capsys) -> None:
    from nash_jax.learn import _closed_loop, _train

    def work(*a, **k):
        raise AssertionError("work started before the output was checked")

    monkeypatch.setattr(_train, "train_many", work)
    monkeypatch.setattr(_closed_loop, "closed_loop", work)
    blocked = tmp_path / "blocked"
    blocked.write_text("a file")
    if command == "train":
        argv = ["train", "--data", str(patched), *TRAIN, "--out", str(blocked / "m")]
    else:
        argv = ["evaluate", "--model", str(trained[1]), "--data", str(patched), "--out", str(blocked)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "--out" in err and str(blocked) in err
