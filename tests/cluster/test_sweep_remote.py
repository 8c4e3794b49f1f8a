"""A sweep run as a remote task, without Ray: what travels to the worker and what lands back."""

from __future__ import annotations

import json
from pathlib import Path

from testbed.executors import pack_folder
from testbed.rl import sweep as S


def test_a_remote_run_resumes_from_its_folder_and_lands_in_place(tmp_path, monkeypatch):
    """The worker gets the dataset's bytes and the run's folder as it was (its checkpoint: the run resumes),
    trains in a scratch folder, and the folder it returns replaces the run's; run.json names the driver's
    dataset, not the worker's copy."""
    ds = tmp_path / "i1-straight.npz"
    ds.write_bytes(b"the dataset")
    spec = S.SweepSpec(dataset=str(ds), out_dir=str(tmp_path / "out"), lambdas=(0.05,), seeds=(3,), steps=20)
    (run,) = S.plan_sweep(spec)
    run.folder.mkdir(parents=True)
    (run.folder / "checkpoint.pt").write_bytes(b"step 10")
    seen = {}

    def train_here(sp, r, intersection, direction):
        seen.update(dataset=Path(sp.dataset).read_bytes(), checkpoint=(r.folder / "checkpoint.pt").read_bytes(),
                    folder=r.folder, target=(intersection, direction), lam=r.lambda_, seed=r.seed)
        (r.folder / "checkpoint.pt").write_bytes(b"step 20")
        (r.folder / "run.json").write_text(json.dumps({"dataset": sp.dataset, "steps": 20}))
        return {}

    monkeypatch.setattr(S, "run_one", train_here)
    monkeypatch.setattr(S, "worker_threads", lambda: None)
    packed = S.remote_run(spec, run, "intersection-1", "straight", ds.read_bytes(), pack_folder(run.folder))
    assert seen["dataset"] == b"the dataset" and seen["checkpoint"] == b"step 10"
    assert seen["folder"] != run.folder and not seen["folder"].exists()  # the scratch folder is gone
    assert seen["target"] == ("intersection-1", "straight") and (seen["lam"], seen["seed"]) == (0.05, 3)
    S._land_run(run, packed)
    assert (run.folder / "checkpoint.pt").read_bytes() == b"step 20"
    assert json.loads((run.folder / "run.json").read_text()) == {"dataset": str(ds), "steps": 20}
    assert sorted(p.name for p in run.folder.parent.iterdir()) == ["seed_3"]  # nothing left beside it
