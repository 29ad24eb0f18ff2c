"""The released predictors in pretrained/: each loads with `load_predictor`, is small, says how it was made
(command, notes, metrics, commit), matches its sha256 in SHA256SUMS, and (real data) predicts its data
better than constant velocity, as a trained model must: nuScenes val for the nuScenes releases, the
held-out test scene of its fold for the ETH/UCY ones."""

import re
from pathlib import Path

import pytest
import torch

from data.datamodule import load_split
from data.eth_ucy import EthUcySource
from models.checkpoint import CheckpointError, instantiate_predictor, load_checkpoint
from models.constant_velocity import ConstantVelocity
from trainers.metrics import TrajectoryMetrics
from trainers.module import load_predictor
from trainers.release import (
    RELEASE_FORMAT,
    SUMS,
    code_commit,
    portable_model_config,
    read_sums,
    release,
    sha256,
)

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"
RELEASES = {
    "agentformer_small_dlow_nuscenes_map": "models.dlow.AgentFormerDLow",
    "agentformer_small_dlow_nuscenes_nomap": "models.dlow.AgentFormerDLow",  # the paper's no-map AgentFormer
    "agentformer_small_dlow_nuscenes_map_benign": "models.dlow.AgentFormerDLow",  # Table C's Benign control
    "agentformer_small_dlow_nuscenes_map_rob_search": "models.dlow.AgentFormerDLow",  # Rob-search, seed 0
    "agentformer_small_dlow_nuscenes_map_rob_ours": "models.dlow.AgentFormerDLow",  # Rob-ours, seed 0
    "agentformer_small_dlow_nuscenes_map_aug": "models.dlow.AgentFormerDLow",  # Aug-AdvDO, seed 0
    "agentformer_small_dlow_nuscenes_map_rob_ours_aug": "models.dlow.AgentFormerDLow",  # Rob-ours + aug
    "agentformer_small_dlow_nuscenes_map_robusttraj": "models.dlow.AgentFormerDLow",  # RobustTraj-style
    "trajectron_nuscenes_map": "models.trajectron.Trajectron",
    "trajectron_nuscenes_nomap": "models.trajectron.Trajectron",  # the paper's no-map Trajectron++
    "trajectron_nuscenes_map_benign": "models.trajectron.Trajectron",  # Table C's Benign control
    "trajectron_nuscenes_map_rob_ours": "models.trajectron.Trajectron",  # Table C's Rob-ours, seed 0
    "trajectron_nuscenes_map_aug": "models.trajectron.Trajectron",  # Table C's Aug-AdvDO, seed 0
    "trajectron_nuscenes_map_rob_search": "models.trajectron.Trajectron",  # Table C's Rob-search, seed 0
    "trajectron_nuscenes_map_rob_ours_aug": "models.trajectron.Trajectron",  # Rob-ours + aug, seed 0
    "trajectron_nuscenes_map_robusttraj": "models.trajectron.Trajectron",  # RobustTraj-style, seed 0
    "trajectron_nuscenes_map_rob_search_tuned": "models.trajectron.Trajectron",  # Rob-search, w = 0.79
    "lstm_nuscenes": "models.lstm.LSTMPredictor",
}
# ETH/UCY releases: name -> (model class, the fold whose test scene they never saw in training)
ETH_RELEASES = {
    "trajectron_eth_eth": ("models.trajectron.Trajectron", "eth"),
    "trajectron_eth_zara1": ("models.trajectron.Trajectron", "zara1"),
    "agentformer_small_eth_univ": ("models.agentformer.AgentFormer", "univ"),
    "agentformer_small_eth_zara1": ("models.agentformer.AgentFormer", "zara1"),
}
ALL_RELEASES = RELEASES | {name: target for name, (target, _) in ETH_RELEASES.items()}


def test_every_release_is_there_small_and_documented():
    files = {p.stem for p in PRETRAINED.glob("*.ckpt")}
    assert set(ALL_RELEASES) <= files, set(ALL_RELEASES) - files
    readme = (PRETRAINED / "README.md").read_text()
    for name, target in ALL_RELEASES.items():
        path = PRETRAINED / f"{name}.ckpt"
        assert path.stat().st_size < 8e6
        ckpt = load_checkpoint(path)  # weights_only=True: tensors and plain data only
        meta = ckpt["release"]
        assert meta["format"] == RELEASE_FORMAT
        assert "python train.py" in meta["command"]
        assert isinstance(meta["notes"], str) and "best: epoch" in meta["notes"]
        assert any(k.startswith("val/minADE_") for k in meta["metrics"])
        assert re.fullmatch(r"[0-9a-f]{40}", meta["commit"])
        assert ckpt["hyper_parameters"]["model_config"]["_target_"] == target
        assert not ckpt["hyper_parameters"]["model_config"].get("predictor_ckpt")  # no file of a run dir
        if "_map" in name or "_nomap" in name:  # the paper's two versions of each model: the name says which
            config = ckpt["hyper_parameters"]["model_config"]
            assert (config.get("predictor") or config)["use_map"] is ("nomap" not in name), name
        assert name in readme
        predictor, _ = load_predictor(path)
        assert type(predictor).__name__ == target.rsplit(".", 1)[1]


def test_release_of_a_dlow_checkpoint_needs_no_stage1_file(tmp_path):
    """A DLow config names its stage-1 checkpoint; the release must not."""
    config = {
        "_target_": "models.dlow.AgentFormerDLow",
        "predictor": {"d_model": 8},
        "predictor_ckpt": "x.ckpt",
    }
    assert portable_model_config(config)["predictor_ckpt"] is None
    ckpt = tmp_path / "run.ckpt"
    torch.save(
        {"state_dict": {"predictor.w": torch.ones(2, dtype=torch.float64)}, "hyper_parameters": {}}, ckpt
    )
    with pytest.raises(CheckpointError, match="model_config"):
        release(ckpt, tmp_path / "out.ckpt", "python train.py", {})


def test_every_release_matches_its_sha256():
    """A silently replaced release fails: every file is in SHA256SUMS (and pretrained/README.md's table)
    with its hash."""
    sums = read_sums(PRETRAINED / SUMS)
    files = sorted(p.name for p in PRETRAINED.glob("*.ckpt"))
    assert sorted(sums) == files
    readme = (PRETRAINED / "README.md").read_text()
    for name in files:
        assert sha256(PRETRAINED / name) == sums[name], f"{name} does not match its sha256 in {SUMS}"
        assert f"`{sums[name]}`" in readme, f"pretrained/README.md does not list the sha256 of {name}"


def test_release_records_notes_metrics_commit_and_its_hash(tmp_path):
    config = {"_target_": "models.constant_velocity.ConstantVelocity", "fut_len": 12, "num_samples": 5}
    ckpt = tmp_path / "run.ckpt"
    weights = {"predictor.w": torch.ones(2, dtype=torch.float64), "predictor.n": torch.tensor(3)}
    torch.save({"state_dict": weights, "hyper_parameters": {"model_config": config}, "epoch": 4}, ckpt)
    out = release(
        ckpt, tmp_path / "rel" / "x.ckpt", "python train.py", {"val/minADE_5": 2.5}, "stopped early"
    )
    meta = load_checkpoint(out)["release"]
    assert (meta["notes"], meta["metrics"], meta["epoch"]) == ("stopped early", {"val/minADE_5": 2.5}, 4)
    head, _ = code_commit()  # None outside a git checkout
    assert meta["commit"] == head and isinstance(meta["dirty"], bool)
    assert head is None or re.fullmatch(r"[0-9a-f]{40}", head)
    state = load_checkpoint(out)["state_dict"]
    assert state["predictor.w"].dtype == torch.float32 and state["predictor.n"].dtype == torch.int64
    assert read_sums(out.parent / SUMS) == {"x.ckpt": sha256(out)}


def release_vs_constant_velocity(name: str, batches: list, k: int, trained: bool = True) -> dict[str, float]:
    """minADE_k of the release (or, `trained=False`, of its architecture freshly initialised) and of
    constant velocity over the same batches (seeded alike)."""
    predictor, _ = load_predictor(PRETRAINED / f"{name}.ckpt")
    if not trained:
        torch.manual_seed(0)
        predictor = instantiate_predictor(
            load_checkpoint(PRETRAINED / f"{name}.ckpt")["hyper_parameters"]["model_config"]
        )
        if hasattr(predictor, "predictor_loaded"):  # DLow: its untrained stage 1 stands in for a trained one
            predictor.predictor_loaded.fill_(True)
    predictor.eval()
    scores = {}
    for label, model in (("model", predictor), ("cv", ConstantVelocity(12, k))):
        metric = TrajectoryMetrics(k)
        torch.manual_seed(0)
        with torch.no_grad():
            for batch in batches:
                metric.update(model(batch, num_samples=k).samples, batch)
        scores[label] = float(metric.compute()[f"minADE_{k}"])
    return scores


@pytest.mark.real_data
@pytest.mark.parametrize("name", sorted(RELEASES))
def test_release_beats_constant_velocity_on_real_val(name, nuscenes_val):
    batch = nuscenes_val.collate(list(range(0, 3790, 60)))  # 64 scenes spread over the split
    scores = release_vs_constant_velocity(name, [batch], k=5)
    assert scores["model"] < 0.8 * scores["cv"], scores


@pytest.mark.real_data
@pytest.mark.parametrize("name", [n for n in sorted(RELEASES) if n.endswith(("_map", "_nomap"))])
def test_the_bar_fails_an_untrained_model_of_the_release_architecture(name, nuscenes_val):
    """The test above earns its place: the same architecture, untrained, does not pass it."""
    batch = nuscenes_val.collate(list(range(0, 3790, 60)))
    scores = release_vs_constant_velocity(name, [batch], k=5, trained=False)
    assert scores["model"] >= 0.8 * scores["cv"], scores


@pytest.mark.real_data
@pytest.mark.parametrize(
    "name",
    [
        # AgentFormer on univ's crowds (up to 57 pedestrians) takes ~15 s
        pytest.param(name, marks=[pytest.mark.slow] if name == "agentformer_small_eth_univ" else [])
        for name in sorted(ETH_RELEASES)
    ],
)
def test_eth_release_beats_constant_velocity_on_its_test_scene(name, data_root, cache_dir):
    """Best-of-20 on 64 records spread over the fold's test split (the scene left out of training)."""
    _, fold = ETH_RELEASES[name]
    test = load_split(EthUcySource(data_root, fold=fold), "test", cache_dir)
    picks = torch.linspace(0, len(test) - 1, 64).long().tolist()
    # 4 scenes per batch: univ's crowds (57 pedestrians) x 20 samples
    batches = [test.collate(picks[start : start + 4]) for start in range(0, len(picks), 4)]
    scores = release_vs_constant_velocity(name, batches, k=20)
    assert scores["model"] < 0.8 * scores["cv"], scores
