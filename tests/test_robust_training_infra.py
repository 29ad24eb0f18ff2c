"""The robust-training experiment's mechanisms: the stage-1 fit cache, raster reuse, the strided
evaluation subset, the scene bootstrap, the victim x row job selection and the resumable grid."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from advdo.advdo import AdvDO
from advdo.bounds import PhysicalBounds
from advdo.fit_cache import FitCache
from advdo.scenes import candidate_fits
from benchmarks import robust_grid
from trainers import bootstrap
from trainers.regimes import build_regime

from .factories import make_batch
from .helpers import CONF, compose_config


def _with_ids(batch, names=None, frame=0):
    b, n = batch.agent_mask.shape
    return batch.replace(
        agent_id=torch.arange(n).expand(b, n).clone(),
        scene_name=names or [f"scene-{i}" for i in range(b)],
        frame=torch.full((b,), frame, dtype=torch.long),
    )


def _fits(batch, cache=None):
    return candidate_fits(batch.replace(hist=batch.hist.clone()), 1.0, PhysicalBounds(), 5, cache)


# ---- fit cache ----


def test_fit_cache_serves_a_rotated_record_its_first_fit_rotated():
    batch = _with_ids(make_batch(4, 4, seed=3))
    cache = FitCache()
    _, _, states, controls, fit = _fits(batch, cache)
    assert len(cache) == len(fit) > 0 and cache.misses == len(fit) and cache.hits == 0
    angle = torch.tensor([0.3, -2.0, 1.0, 3.0])
    turned = batch.rotated(angle)
    _, _, s2, c2, f2 = _fits(turned, cache)
    assert cache.hits == len(fit)
    assert torch.equal(c2, controls) and torch.equal(f2, fit)  # controls are rotation invariant
    eligible, *_ = _fits(batch)
    scene_of_fit = eligible.nonzero(as_tuple=True)[0]
    expected_xy = torch.stack(
        [
            torch.cos(angle[scene_of_fit])[:, None] * states[..., 0]
            - torch.sin(angle[scene_of_fit])[:, None] * states[..., 1],
            torch.sin(angle[scene_of_fit])[:, None] * states[..., 0]
            + torch.cos(angle[scene_of_fit])[:, None] * states[..., 1],
        ],
        -1,
    )
    assert torch.allclose(s2[..., :2], expected_xy, atol=1e-4)
    assert torch.allclose(s2[..., 2], states[..., 2] + angle[scene_of_fit][:, None], atol=1e-5)
    assert torch.equal(s2[..., 3], states[..., 3])
    # a fresh fit of the turned scene agrees with the served one (the fit is rotation equivariant up to
    # its optimiser's round-off)
    _, _, fresh, _, fresh_fit = _fits(turned)
    assert (fresh[..., :2] - s2[..., :2]).norm(dim=-1).max() < 0.01
    assert torch.allclose(fresh_fit, f2, atol=1e-3)


def test_fit_cache_keys_on_scene_frame_and_agent_and_refits_a_changed_history():
    batch = _with_ids(make_batch(2, 4, seed=5))
    cache = FitCache()
    _, _, _, controls, _ = _fits(batch, cache)
    # the same agents in other scenes / frames are other records: no hit
    _fits(_with_ids(batch, names=["other-0", "other-1"]), cache)
    _fits(_with_ids(batch, frame=7), cache)
    assert cache.hits == 0 and len(cache) == 3 * len(controls)
    # another agent order under the same ids: every fit must follow its own agent, not its slot
    swapped = batch.replace(agent_id=batch.agent_id.flip(-1))
    fresh = _fits(swapped)
    served = _fits(swapped, cache)
    assert cache.hits == 0  # the ids now name histories the cache holds for other agents: refitted
    assert torch.allclose(served[3], fresh[3])
    # a moved history (augmentation, an attack) under a known key is refitted, not served stale
    moved = batch.replace(hist=batch.hist + torch.tensor([0.0, 0.5]))
    hits = cache.hits
    out = _fits(moved, cache)
    assert cache.hits == hits
    assert torch.allclose(out[3], _fits(moved)[3])
    # and the refit replaced the entry
    _fits(moved, cache)
    assert cache.hits == hits + len(controls)


def test_adversarial_regime_gives_its_training_attack_one_fit_cache(tmp_path):
    cfg = compose_config("train", ["regime.val_attacks=[]", "regime.selection=clean"], tmp_path)
    regime = build_regime(cfg, None)
    assert isinstance(regime.attack, AdvDO) and isinstance(regime.attack.fit_cache, FitCache)
    step_attack = regime.step_attack((0, 3, 0))
    assert step_attack.fit_cache is regime.attack.fit_cache  # shared by every step of the run


# ---- raster reuse ----


@pytest.mark.parametrize("how", ["index", "rotated"])
def test_converted_raster_is_carried_by_index_and_rotated_not_converted_again(how):
    maps = make_batch(3, 2, with_maps=True).maps
    cached = maps.float_image(torch.float32)
    cached.fill_(0.25)  # a marker no conversion of the 0/255 image can produce
    out = maps.index(torch.tensor([2, 0])) if how == "index" else maps.rotated(torch.zeros(3))
    assert (out.float_image(torch.float32) == 0.25).all()
    assert out.image.shape[0] == (2 if how == "index" else 3)


# ---- strided evaluation subset ----


@pytest.mark.real_data
def test_strided_test_split_keeps_every_val_scene(data_root, cache_dir):
    from data.datamodule import datamodule_from_config

    cfg = compose_config("train", ["data=nuscenes", "data.test_split=val", "data.test_stride=4"])
    dm = datamodule_from_config(cfg.data, cache_dir)
    full, sub = dm.dataset("val"), dm.dataset("test")
    names_full, names_sub = np.asarray(full.arrays.scene_name), np.asarray(sub.arrays.scene_name)
    assert set(names_sub) == set(names_full) and len(set(names_full)) == 185
    counts = {s: int((names_full == s).sum()) for s in set(names_full)}
    assert len(sub) == sum(math.ceil(c / 4) for c in counts.values())
    assert len(dm.dataset("val")) == len(full)  # validation is not thinned


def test_test_stride_must_be_a_positive_integer():
    from data.datamodule import TrajectoryDataModule
    from data.tables import DataError

    with pytest.raises(DataError, match="data.test_stride"):
        TrajectoryDataModule(source=None, test_stride=0)


# ---- bootstrap over scenes ----


def _clustered(scenes: int, per_scene: int, seed: int, shift: float = 0.0):
    """Records whose error is a per-scene level (records of a scene perfectly correlated) + noise."""
    rng = np.random.default_rng(seed)
    level = rng.normal(3.0, 1.0, scenes)
    names = np.repeat([f"s{i}" for i in range(scenes)], per_scene)
    err = np.repeat(level, per_scene) + rng.normal(0, 0.05, scenes * per_scene) + shift
    return {"scene": names.tolist(), "agents": [1.0] * len(names), "minADE_5": err.tolist()}, level


def test_scene_bootstrap_interval_is_that_of_the_scenes_not_of_the_records():
    records, level = _clustered(60, 24, seed=1)
    est = bootstrap.mean_ci(records, "minADE_5", replicates=4000)
    half = (est["hi"] - est["lo"]) / 2
    expected = 1.96 * level.std(ddof=1) / math.sqrt(60)  # 60 independent scenes, not 1,440 records
    assert est["scenes"] == 60
    assert 0.8 * expected < half < 1.2 * expected
    assert est["lo"] < np.mean(records["minADE_5"]) < est["hi"]


def test_paired_difference_cancels_the_scene_levels():
    a, _ = _clustered(60, 24, seed=2, shift=0.1)
    b, _ = _clustered(60, 24, seed=2)
    diff = bootstrap.paired_difference(a, b, "minADE_5", replicates=2000)
    assert diff["value"] == pytest.approx(0.1, abs=1e-9)
    assert diff["lo"] > 0.05 and diff["hi"] < 0.15  # scene spread (SD 1 m) cancels; unpaired it would not
    with pytest.raises(ValueError, match="same scenes"):
        bootstrap.paired_difference(a, {**b, "scene": ["x"] * len(b["scene"])}, "minADE_5")


def test_gain_removed_is_the_share_of_the_attack_gain():
    clean, _ = _clustered(30, 5, seed=3)
    attacked = {**clean, "minADE_5": [v + 2.0 for v in clean["minADE_5"]]}
    robust = {**clean, "minADE_5": [v + 0.5 for v in clean["minADE_5"]]}
    out = bootstrap.gain_removed(attacked, robust, clean, "minADE_5", replicates=200)
    assert out["value"] == pytest.approx(0.75) and out["lo"] == pytest.approx(0.75)


# ---- victim x row job selection ----


@pytest.mark.parametrize(
    "row",
    [
        "benign",
        "rob_ours",
        "rob_ours_fast",
        "rob_ours_tuned",
        "rob_ours_aug",
        "robusttraj",
        "rob_ours_sparse",
        "rob_ours_sparse_fast",
        "rob_ours_tuned_x3",
        "rob_search_tuned",
        "rob_search_half",
    ],
)
def test_victim_and_row_compose_into_the_victims_model_and_data_with_the_rows_regime(row):
    cfg = compose_config("train", ["victim=trajectron_nuscenes_map", f"experiment={row}"])
    assert cfg.model._target_ == "models.trajectron.Trajectron" and list(cfg.model.node_types) == ["VEHICLE"]
    assert cfg.data.name == "nuscenes" and cfg.data.train_split == "train:fit"
    assert cfg.data.val_split == "train:tune" and cfg.trainer.max_epochs == 1
    assert cfg.init_ckpt.endswith("pretrained/trajectron_nuscenes_map.ckpt")
    assert cfg.optim.scheduler._target_.endswith("ExponentialLR")
    expected = "trainers.regimes.Benign" if row == "benign" else "trainers.regimes.Adversarial"
    assert cfg.regime._target_ == expected
    if row == "rob_ours_fast":
        assert cfg.regime.attack_steps == 1 and list(cfg.attack.random_start) == [1.0, 0.05]
        assert cfg.attack.acc_step == pytest.approx(1.0)
    if row in ("rob_ours_tuned", "rob_ours_aug", "rob_ours_tuned_x3"):  # the sweep's w on PGD-10
        assert cfg.regime.clean_weight == pytest.approx(0.79) and cfg.regime.attack_steps == 10
        assert (cfg.regime.augmenter is not None) == (row == "rob_ours_aug")  # aug: the only difference
        steps = (0.3, 0.03) if row == "rob_ours_tuned_x3" else (0.1, 0.01)  # x3: the training attack's
        assert (cfg.attack.acc_step, cfg.attack.curvature_step) == pytest.approx(steps)
    elif row.startswith("rob_search_"):  # Rob-search's attack with Rob-ours' swept weight / RobustTraj's
        weight = "rob_ours_tuned" if row == "rob_search_tuned" else "robusttraj"
        other = compose_config("train", ["victim=trajectron_nuscenes_map", f"experiment={weight}"])
        search = compose_config("train", ["victim=trajectron_nuscenes_map", "experiment=rob_search"])
        assert cfg.regime.clean_weight == pytest.approx(other.regime.clean_weight)
        assert cfg.attack == search.attack and cfg.attack._target_ == "advdo.search.Search"
    elif row != "robusttraj":
        assert cfg.get("regime").get("clean_weight", 0.0) == 0.0
    if row.startswith("rob_ours_sparse"):  # rob_ours_tuned's hybrid in expectation over batches
        tuned = compose_config("train", ["victim=trajectron_nuscenes_map", "experiment=rob_ours_tuned"])
        assert cfg.regime.adv_fraction == pytest.approx(1 - tuned.regime.clean_weight)
        fast = row.endswith("fast")
        assert (
            cfg.regime.attack_steps == (1 if fast else 10)
            and (cfg.attack.get("random_start") is not None) == fast
        )
    else:
        assert cfg.regime.get("adv_fraction", 1.0) == 1.0


@pytest.mark.parametrize("victim", ["trajectron_nuscenes_map", "agentformer_small_dlow_nuscenes_map"])
def test_victim_builds_the_architecture_of_its_release(victim):
    """The victim's model config must rebuild exactly the released predictor it fine-tunes."""
    from omegaconf import OmegaConf

    from models.checkpoint import load_checkpoint

    cfg = compose_config("train", [f"victim={victim}", "experiment=benign"])
    stored = load_checkpoint(cfg.init_ckpt, key="init_ckpt")["hyper_parameters"]["model_config"]
    mine = OmegaConf.to_container(cfg.model, resolve=True)
    assert {k: v for k, v in mine.items() if k in stored} == stored


def test_the_joint_agentformer_victim_differs_from_the_qnet_only_one_in_what_it_trains_alone():
    from omegaconf import OmegaConf

    configs = [
        OmegaConf.to_container(compose_config("train", [f"victim={v}", "experiment=benign"]))
        for v in ("agentformer_small_dlow_nuscenes_map", "agentformer_small_dlow_nuscenes_map_joint")
    ]
    qnet, joint = configs
    assert not qnet["model"]["finetune_predictor"] and joint["model"]["finetune_predictor"]
    for cfg in configs:
        del cfg["model"]["finetune_predictor"], cfg["victim"], cfg["tags"]
    assert qnet == joint


def test_two_experiment_overrides_keep_only_the_last_which_is_why_victims_exist():
    """The documented defect: `experiment=<recipe> experiment=<row>` silently drops the recipe."""
    cfg = compose_config("train", ["experiment=trajectron_nuscenes", "experiment=rob_ours"])
    assert cfg.model._target_ != "models.trajectron.Trajectron"  # the recipe was dropped
    fixed = compose_config("train", ["victim=trajectron_nuscenes_map", "experiment=rob_ours"])
    assert fixed.model._target_ == "models.trajectron.Trajectron"


# ---- the resumable grid ----


def _fake_runs(monkeypatch, tmp_path):
    """run_logged stand-in: records each command and writes what train.py / eval.py would."""
    commands = []

    def run(command, log, env):
        commands.append(command)
        args = dict(a.split("=", 1) for a in command[2:] if "=" in a)
        out = Path(args["hydra.run.dir"])
        out.mkdir(parents=True, exist_ok=True)
        if command[1] == "train.py":
            (out / "checkpoints").mkdir(exist_ok=True)
            torch.save(
                {
                    "state_dict": {"predictor.w": torch.ones(1), "regime.x": torch.zeros(1)},
                    "hyper_parameters": {"model_config": {"_target_": "m"}},
                    "global_step": 7,
                },
                out / "checkpoints" / "last.ckpt",
            )
            (out / "metrics.json").write_text(json.dumps({"val/minADE_5": 2.0}))
        else:
            attack = args["attacks"].strip("[]")
            records = {"scene": ["a", "b"], "agents": [1.0, 2.0], "minADE_5": [1.0, 4.0]}
            (out / "records.json").write_text(json.dumps({attack: records}))
            (out / "robustness.json").write_text(json.dumps({attack: {"minADE_5": 3.0, "seconds": 0.5}}))
            (out / ".hydra").mkdir(exist_ok=True)
            overrides = [a for a in command[2:] if not a.startswith("hydra.")]
            (out / ".hydra" / "overrides.yaml").write_text("".join(f"- {a}\n" for a in overrides))
        return robust_grid.Cost(seconds=1.0, cpu_seconds=0.25)

    monkeypatch.setattr(robust_grid, "run_logged", run)
    return commands


def test_grid_commands_cost_their_own_cpu_time_not_the_wall_clock(tmp_path):
    """The cost table divides CPU seconds, which do not grow when jobs share the cores; a sleeping
    command costs wall time but next to no CPU time, a busy one about as much CPU time as wall."""
    env = dict(os.environ)
    log = tmp_path / "job.log"
    sleeping = robust_grid.run_logged([sys.executable, "-c", "import time; time.sleep(1.0)"], log, env)
    busy = "import time\nt = time.process_time()\nwhile time.process_time() - t < 1.0: pass"
    working = robust_grid.run_logged([sys.executable, "-c", busy], log, env)
    assert sleeping.seconds >= 1.0 and sleeping.cpu_seconds < 0.5
    assert working.cpu_seconds >= 1.0
    with pytest.raises(RuntimeError, match="exit 3: "):
        robust_grid.run_logged([sys.executable, "-c", "raise SystemExit(3)"], log, env)


def test_grid_trains_evaluates_and_then_skips_a_finished_job(monkeypatch, tmp_path):
    commands = _fake_runs(monkeypatch, tmp_path)
    job = robust_grid.Job("trajectron_nuscenes_map", "benign", 0)
    result = robust_grid.run_job(job, tmp_path, ["none"], 4, [], [], 1)
    assert [c[1] for c in commands] == ["train.py", "eval.py"]
    assert "ckpt_path" not in " ".join(commands[0])
    assert "data.test_stride=4" in commands[1] and "eval.records=true" in commands[1]
    d = job.dir(tmp_path)
    weights = torch.load(d / "weights.ckpt", weights_only=True)
    assert list(weights["state_dict"]) == ["predictor.w"]  # no optimizer / regime state
    assert not (d / "checkpoints").exists()
    assert result["train"]["optimizer_steps"] == 7
    assert result["train"]["seconds"] == 1.0 and result["train"]["cpu_seconds"] == 0.25
    assert result["attacks"]["none"]["cpu_seconds"] == 0.25 and result["train"]["cpu"]
    robust_grid.run_job(job, tmp_path, ["none"], 4, [], [], 1)
    assert len(commands) == 2  # finished: nothing run again
    robust_grid.run_job(job, tmp_path, ["none", "opt_init"], 4, [], [], 1)
    assert [c[1] for c in commands[2:]] == ["eval.py"] and "attacks=[opt_init]" in commands[2]
    assert set(robust_grid.finished(tmp_path, job.victim)[0]["records"]) == {"none", "opt_init"}
    robust_grid.run_job(job, tmp_path, ["opt_init@5"], 4, [], [], 1)  # the pilot's 5-step check
    assert "attacks=[opt_init]" in commands[3] and "+attack_overrides.opt_init.steps=5" in commands[3]
    assert set(robust_grid.finished(tmp_path, job.victim)[0]["records"]) == {"none", "opt_init", "opt_init@5"}


def test_grid_resumes_training_from_last_ckpt_and_evaluates_existing_weights(monkeypatch, tmp_path):
    commands = _fake_runs(monkeypatch, tmp_path)
    job = robust_grid.Job("trajectron_nuscenes_map", "rob_ours", 1)
    d = job.dir(tmp_path)
    (d / "checkpoints").mkdir(parents=True)
    (d / "checkpoints" / "last.ckpt").write_bytes(b"")  # an interrupted run's checkpoint
    robust_grid.run_job(job, tmp_path, ["none"], 4, [], [], 1)
    assert f"ckpt_path={d / 'checkpoints' / 'last.ckpt'}" in commands[0]
    other = robust_grid.Job("trajectron_nuscenes_map", "benign", 1)
    od = other.dir(tmp_path)
    od.mkdir(parents=True)
    (od / "weights.ckpt").write_bytes((d / "weights.ckpt").read_bytes())
    (od / "train.json").write_text(json.dumps({"seconds": 5.0, "optimizer_steps": 7, "val": {}}))
    robust_grid.run_job(other, tmp_path, ["none"], 4, [], [], 1)
    assert [c[1] for c in commands[2:]] == ["eval.py"]  # trained already: only evaluated


def test_grid_refuses_to_retrain_a_job_whose_results_outlived_its_weights(monkeypatch, tmp_path):
    """Weights are not committed: on a fresh clone, asking an evaluated job for one more attack must not
    train it again and score the new attack on other weights than the row's earlier attacks."""
    commands = _fake_runs(monkeypatch, tmp_path)
    job = robust_grid.Job("trajectron_nuscenes_map", "benign", 0)
    robust_grid.run_job(job, tmp_path, ["none"], 4, [], [], 1)
    (job.dir(tmp_path) / "weights.ckpt").unlink()
    with pytest.raises(RuntimeError, match=r"results under \['none'\] but its weights are gone"):
        robust_grid.run_job(job, tmp_path, ["none", "opt_init"], 4, [], [], 1)
    assert [c[1] for c in commands] == ["train.py", "eval.py"]  # nothing trained again


def test_grid_job_whose_training_left_no_checkpoint_fails_alone(monkeypatch, tmp_path):
    """A train.py that exits 0 without a checkpoint (Lightning stopped by a signal did, before train.py
    said so) is a failed job, the error the grid reports and goes on after, not a crash of the grid."""
    monkeypatch.setattr(robust_grid, "run_logged", lambda command, log, env: robust_grid.Cost(1.0, 1.0))
    job = robust_grid.Job("trajectron_nuscenes_map", "benign", 0)
    with pytest.raises(RuntimeError, match="wrote no .*last.ckpt: no weights to evaluate"):
        robust_grid.run_job(job, tmp_path, ["none"], 4, [], [], 1)
    assert not (job.dir(tmp_path) / "weights.ckpt").exists()


def test_grid_job_with_a_damaged_result_file_fails_alone_and_the_grid_exits_1(monkeypatch, tmp_path, capsys):
    """Any error inside one job (here its result.json was cut short) fails that job only: the next job
    runs, the table is built from the readable jobs, and the grid's exit status says something failed."""
    commands = _fake_runs(monkeypatch, tmp_path)
    victim = "trajectron_nuscenes_map"
    damaged = robust_grid.Job(victim, "benign", 0).dir(tmp_path) / "result.json"
    damaged.parent.mkdir(parents=True)
    damaged.write_text('{"job": "trajectron_nuscenes_map/benign/seed0", "attacks": {')
    argv = ["--victim", victim, "--root", str(tmp_path), "--jobs", "benign:0", "rob_ours:0"]
    with pytest.raises(SystemExit, match=r"1 of 2 jobs failed .*: trajectron_nuscenes_map/benign/seed0$"):
        robust_grid.main([*argv, "--attacks", "none", "--workers", "1"])
    out, err = capsys.readouterr()
    assert f"[failed] {victim}/benign/seed0: ValueError: {damaged}: unreadable" in out
    assert f"[done] {victim}/rob_ours/seed0" in out
    assert f"[left out of the table] {damaged.parent}" in err
    assert [c[1] for c in commands] == ["train.py", "eval.py"]  # rob_ours only
    assert [job["row"] for job in robust_grid.finished(tmp_path, victim)] == ["rob_ours"]


def test_grid_reports_each_jobs_own_duration_not_the_time_since_the_grid_started(
    monkeypatch, tmp_path, capsys
):
    clock = [1000.0]

    def three_minute_job(*args, **kwargs):
        clock[0] += 180.0

    monkeypatch.setattr(robust_grid.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(robust_grid, "run_job", three_minute_job)
    monkeypatch.setattr(robust_grid, "table", lambda root, victim: {})
    argv = ["--victim", "trajectron_nuscenes_map", "--root", str(tmp_path), "--jobs", "benign:0,1"]
    robust_grid.main([*argv, "--attacks", "none", "--workers", "1"])
    done = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[done]")]
    assert done == [
        "[done] trajectron_nuscenes_map/benign/seed0 in 3.0 min (the grid has run 3.0 min)",
        "[done] trajectron_nuscenes_map/benign/seed1 in 3.0 min (the grid has run 6.0 min)",
    ]


def test_grid_enters_a_finished_evaluation_it_has_no_result_of_instead_of_rerunning_it(monkeypatch, tmp_path):
    commands = _fake_runs(monkeypatch, tmp_path)
    job = robust_grid.Job("trajectron_nuscenes_map", "benign", 0)
    robust_grid.run_job(job, tmp_path, ["none", "opt_init"], 4, [], [], 1)
    result_path = job.dir(tmp_path) / "result.json"
    result = json.loads(result_path.read_text())
    del result["attacks"]["opt_init"]  # the grid stopped after eval.py finished, before it wrote this
    result_path.write_text(json.dumps(result))
    result = robust_grid.run_job(job, tmp_path, ["none", "opt_init"], 4, [], [], 1)
    assert len(commands) == 3  # train, none, opt_init: nothing rerun
    assert result["attacks"]["opt_init"]["reused"] and result["attacks"]["opt_init"]["seconds"] == 0.5
    del result["attacks"]["opt_init"]
    result_path.write_text(json.dumps(result))
    robust_grid.run_job(job, tmp_path, ["none", "opt_init"], 4, [], ["eval.bounds=none"], 1)
    assert len(commands) == 4  # other overrides: that evaluation is not this one, so it runs again


def test_grid_defended_row_evaluates_the_undefended_rows_weights_under_the_defence(monkeypatch, tmp_path):
    commands = _fake_runs(monkeypatch, tmp_path)
    (job,) = robust_grid.parse_jobs("trajectron_nuscenes_map", ["benign+randomized_smoothing@0.1:0"])
    with pytest.raises(RuntimeError, match="list benign:0 before it"):
        robust_grid.run_job(job, tmp_path, ["none"], 4, [], [], 1)
    assert commands == []  # a defence trains nothing
    robust_grid.run_job(robust_grid.Job(job.victim, "benign", 0), tmp_path, ["none"], 4, [], [], 1)
    result = robust_grid.run_job(job, tmp_path, ["none", "adaptive"], 4, [], [], 1)
    assert [c[1] for c in commands] == ["train.py", "eval.py", "eval.py", "eval.py"]
    benign_weights = job.trained.dir(tmp_path) / "weights.ckpt"
    for command in commands[2:]:
        assert f"ckpt_path={benign_weights}" in command
        assert "defence=randomized_smoothing" in command and "defence.sigma=0.1" in command
    assert "data.test_stride=4" in commands[2] and "data.test_stride=8" in commands[3]  # adaptive: 8th
    assert result["attacks"]["adaptive"]["stride"] == 8 and result["train"]["optimizer_steps"] == 7
    assert {r["row"] for r in robust_grid.finished(tmp_path, job.victim)} == {
        "benign",
        "benign+randomized_smoothing@0.1",
    }
    for bad in ("benign+no_such_defence:0", "benign+trajectory_smoothing@x:0", "nope+trajectory_smoothing"):
        with pytest.raises(SystemExit):
            robust_grid.parse_jobs(job.victim, [bad])


@pytest.mark.parametrize("defence", sorted(p.stem for p in (CONF / "defence").glob("*.yaml")))
def test_every_defence_option_names_the_parameter_its_grid_rows_set(defence):
    """`<row>+<defence>@<value>` sets DEFENCE_PARAMETER[defence]: each conf/defence option needs one, and
    it must be a key of the composed defence (so `@<value>` cannot set a key the defence ignores)."""
    cfg = compose_config("eval", [f"defence={defence}"])
    assert robust_grid.DEFENCE_PARAMETER[defence] in cfg.defence


def test_grid_goal_is_the_share_of_benigns_attack_gain_removed_and_the_clean_cost(tmp_path):
    victim, scenes = "v", ["a", "a", "b", "c"]

    def records(error, clean=None):
        out = {"scene": scenes, "agents": [1.0] * 4, "minADE_5": error}
        return out if clean is None else {**out, "benign/minADE_5": clean}

    # Benign: clean 2 over all records, 1.5 on the records the attack scored, attacked 4: its gain there is
    # 2.5; robust: clean 2.2 (+10 %), attacked 3, so it removes (4 - 3) / (4 - 1.5) = 40 % of the gain
    evals = {
        "benign": {"none": records([2.0] * 4), "adaptive@30": records([4.0] * 4, [1.0, 1.0, 2.0, 2.0])},
        "rob_ours": {"none": records([2.2] * 4), "adaptive@30": records([2.0, 4.0, 3.0, 3.0], [2.2] * 4)},
    }
    for row, attacks in evals.items():
        d = tmp_path / victim / row / "seed0"
        for attack, recs in attacks.items():
            (d / "eval" / attack).mkdir(parents=True)
            name = attack.partition("@")[0]  # eval.py names the row after the attack, not its steps
            (d / "eval" / attack / "records.json").write_text(json.dumps({name: recs}))
        train = {"seconds": 1.0, "optimizer_steps": 5}
        result = {"row": row, "seed": 0, "attacks": dict.fromkeys(attacks, {}), "train": train}
        (d / "result.json").write_text(json.dumps(result))
    out = robust_grid.table(tmp_path, victim, replicates=300)
    goal = out["goal"]["rob_ours"]
    assert goal["clean_cost"]["value"] == pytest.approx(0.1)
    assert goal["gain_removed/adaptive@30"]["value"] == pytest.approx(0.4)
    text = (tmp_path / victim / "table.md").read_text()
    assert "| rob_ours | +10.0 % [" in text and "| rob_ours | 1 | adaptive@30 |" in text
    # the goal is judged under the adaptive attack: its trade-off plot is drawn beside Opt-init's
    assert (tmp_path / victim / "tradeoff_adaptive_30.png").stat().st_size > 1000
    # a second Benign seed (clean 3) and a defended row of seed 1 only: that row is compared with the
    # weights it wraps (Benign seed 1), not with the mean over Benign's seeds
    for row, error in (("benign", 3.0), ("benign+trajectory_smoothing", 3.3)):
        d = tmp_path / victim / row / "seed1"
        (d / "eval" / "none").mkdir(parents=True)
        (d / "eval" / "none" / "records.json").write_text(json.dumps({"none": records([error] * 4)}))
        train = {"seconds": 1.0, "optimizer_steps": 5}
        (d / "result.json").write_text(
            json.dumps({"row": row, "seed": 1, "attacks": {"none": {}}, "train": train})
        )
    out = robust_grid.table(tmp_path, victim, replicates=300)
    # Benign seed 1 has no adaptive evaluation: that column rests on seed 0 alone (and says so), while the
    # clean cost averages both Benign seeds (clean 2 and 3)
    assert out["goal"]["rob_ours"]["gain_removed/adaptive@30"]["value"] == pytest.approx(0.4)
    assert out["goal"]["rob_ours"]["clean_cost"]["value"] == pytest.approx(2.2 / 2.5 - 1)
    assert out["rows"]["benign"]["adaptive@30"]["seeds"] == [0]
    assert "| benign | 1 | adaptive@30 |" in (tmp_path / victim / "table.md").read_text()
    assert out["goal"]["benign+trajectory_smoothing"]["clean_cost"]["value"] == pytest.approx(0.1)
    diff = out["rows"]["benign+trajectory_smoothing"]["none"]["minADE_5"]["diff_vs_benign"]["value"]
    assert diff == pytest.approx(0.3)


def test_grid_table_pairs_rows_with_benign_on_the_same_scenes(tmp_path):
    victim = "v"
    for row, shift in (("benign", 0.0), ("rob_ours", -0.5)):
        for seed in (0, 1):
            d = tmp_path / victim / row / f"seed{seed}"
            (d / "eval" / "opt_init").mkdir(parents=True)
            recs, _ = _clustered(20, 3, seed=seed, shift=shift)
            (d / "eval" / "opt_init" / "records.json").write_text(json.dumps({"opt_init": recs}))
            (d / "result.json").write_text(
                json.dumps(
                    {
                        "row": row,
                        "seed": seed,
                        "attacks": {"opt_init": {}},
                        "train": {
                            "seconds": 10.0 * (1 + (row != "benign")),
                            "optimizer_steps": 5,
                            # seed 0 measured CPU time (3x Benign's), seed 1 predates it
                            **(
                                {"cpu_seconds": 4.0 * (1 + 2 * (row != "benign")), "cpu": "Test CPU"}
                                if seed == 0
                                else {}
                            ),
                        },
                    }
                )
            )
    out = robust_grid.table(tmp_path, victim, replicates=500)
    cell = out["rows"]["rob_ours"]["opt_init"]["minADE_5"]
    assert cell["diff_vs_benign"]["value"] == pytest.approx(-0.5, abs=1e-9)
    assert cell["diff_vs_benign"]["hi"] < -0.4  # paired: the scene levels cancel
    assert len(cell["per_seed"]) == 2 and cell["seed_sd"] is not None
    assert "| rob_ours | 2 | opt_init |" in (tmp_path / victim / "table.md").read_text()
    markdown = (tmp_path / victim / "table.md").read_text()
    assert "| rob_ours | 5 | 20 | 2.00 | 12 (1 of 2) | 3.00 |" in markdown  # the CPU ratio, not the wall's
    assert "CPU seconds measured on: Test CPU." in markdown
    assert not (tmp_path / victim / "tradeoff.png").exists()  # needs the clean row too
    for row, seed in [(r, s) for r in ("benign", "rob_ours") for s in (0, 1)]:
        d = tmp_path / victim / row / f"seed{seed}"
        (d / "eval" / "none").mkdir()
        recs, _ = _clustered(20, 3, seed=0)
        (d / "eval" / "none" / "records.json").write_text(json.dumps({"none": recs}))
        result = json.loads((d / "result.json").read_text())
        result["attacks"]["none"] = {}
        (d / "result.json").write_text(json.dumps(result))
    robust_grid.table(tmp_path, victim, replicates=100)
    assert (tmp_path / victim / "tradeoff.png").stat().st_size > 1000
    text = robust_grid.compare(tmp_path, victim, "rob_ours", "benign", replicates=200)
    assert "| opt_init | -0.500 [" in text and "| none | 0.000 [" in text
    other = tmp_path / "other_arm" / "rob_ours"  # another victim's row on the same scenes
    shutil.copytree(tmp_path / victim / "benign", other)
    for path in other.glob("seed*/result.json"):
        path.write_text(json.dumps({**json.loads(path.read_text()), "row": "rob_ours"}))
    text = robust_grid.compare(tmp_path, victim, "rob_ours", "other_arm:rob_ours", replicates=200)
    assert (
        "| opt_init | -0.500 [" in text
        and (tmp_path / victim / "compare_rob_ours_vs_other_arm--rob_ours.md").exists()
    )
    with pytest.raises(SystemExit, match="no finished jobs of rob_search for other_arm"):
        robust_grid.compare(tmp_path, victim, "rob_ours", "other_arm:rob_search", replicates=50)


def test_dlow_finetune_predictor_trains_stage_one_too(tmp_path):
    from hydra.utils import instantiate

    for flag in (False, True):
        cfg = compose_config(
            "train", ["victim=agentformer_small_dlow_nuscenes_map", f"model.finetune_predictor={flag}"]
        )
        model = instantiate(cfg.model)
        groups = model.param_groups(1e-3)
        trained = {id(p) for g in groups for p in g["params"]}
        stage1 = {id(p) for p in model.predictor.parameters()}
        assert (stage1 <= trained) is flag and (not stage1 & trained) is (not flag)
        model.train()
        assert not model.predictor.training  # stage 1 runs in eval mode either way


def test_sweep_plot_reads_every_finished_trial_and_finds_the_best(tmp_path):
    from benchmarks import sweep_plot

    for i, (w, objective) in enumerate([(0.1, 3.4), (0.5, 3.2), (0.7, 3.3)]):
        job = tmp_path / str(i)
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(f"- regime.clean_weight={w}\n- experiment=rob_ours\n")
        (job / "metrics.json").write_text(
            json.dumps(
                {
                    "val/selection_minADE_5": objective,
                    "val/minADE_5": 3.0,
                    "val_adv/a/minADE_5": 2 * objective - 3.0,
                    "val_adv/b/minADE_5": 3.1,
                    "val_adv/clean/minADE_5": 4.5,  # the clean term of the attacked batches, not an attack
                }
            )
        )
    (tmp_path / "3" / ".hydra").mkdir(parents=True)  # a trial still running: no metrics yet
    rows = sweep_plot.trials(tmp_path, "regime.clean_weight", "val/selection_minADE_5")
    assert [r["regime.clean_weight"] for r in rows] == [0.1, 0.5, 0.7]
    assert rows[0]["worst_attacked_minADE_5"] == pytest.approx(3.8)
    assert rows[1]["worst_attacked_minADE_5"] == pytest.approx(3.4)
    assert rows[0]["val_adv/clean/minADE_5"] == 4.5
    out = sweep_plot.plot(rows, "regime.clean_weight", "val/selection_minADE_5", tmp_path / "s.png", "t")
    assert out.stat().st_size > 1000


def test_grid_augmentation_table_compares_each_augmented_row_with_the_row_it_augments(tmp_path):
    victim, scenes = "agentformer_v", ["a", "a", "b", "c"]
    # aug_advdo augments benign (2.0 -> 1.8: -10 %); rob_ours_aug augments rob_ours_tuned (2.5 -> 2.0: -20 %),
    # not benign (which would read 0 %)
    clean = {"benign": 2.0, "aug_advdo": 1.8, "rob_ours_tuned": 2.5, "rob_ours_aug": 2.0}
    for row, error in clean.items():
        d = tmp_path / victim / row / "seed0"
        (d / "eval" / "none").mkdir(parents=True)
        recs = {"scene": scenes, "agents": [1.0] * 4, "minADE_5": [error] * 4, "minFDE_5": [2 * error] * 4}
        (d / "eval" / "none" / "records.json").write_text(json.dumps({"none": recs}))
        train = {"seconds": 1.0, "optimizer_steps": 5}
        (d / "result.json").write_text(
            json.dumps({"row": row, "seed": 0, "attacks": {"none": {}}, "train": train})
        )
    out = robust_grid.table(tmp_path, victim, replicates=200)["augmentation"]
    assert out["aug_advdo"]["base"] == "benign"
    assert out["aug_advdo"]["change"]["none/minADE_5"]["value"] == pytest.approx(-0.1)
    assert out["rob_ours_aug"]["change"]["none/minFDE_5"]["value"] == pytest.approx(-0.2)
    text = (tmp_path / victim / "table.md").read_text()
    assert "| rob_ours_aug | rob_ours_tuned | 1 vs 1 | -20.0 % [-20.0, -20.0] (-20.0 % [" in text
    assert "| paper (AgentFormer, full size, clean) | benign | - | -7.7 % (-6.3 %) |" in text


def test_cpu_model_names_the_machine_where_cpuinfo_is_missing(monkeypatch):
    """Benchmarks record the CPU beside their ratios; without /proc/cpuinfo (macOS) and with an empty
    platform.processor() (common on Linux) the name falls back to the machine string, never ''."""
    import platform

    from benchmarks import report

    monkeypatch.setattr(report.Path, "read_text", lambda self, *a, **k: (_ for _ in ()).throw(OSError()))
    monkeypatch.setattr(platform, "processor", lambda: "")
    monkeypatch.setattr(platform, "machine", lambda: "arm64")
    assert report.cpu_model() == "arm64"
    monkeypatch.undo()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file() and "model name" in cpuinfo.read_text():
        expected = next(ln for ln in cpuinfo.read_text().splitlines() if ln.startswith("model name"))
        assert report.cpu_model() == expected.split(":", 1)[1].strip()
