"""The released predictors in pretrained/: each loads with `load_predictor`, is small, says how it was made,
and (real data) predicts its data better than constant velocity, as a trained model must: nuScenes val for
the nuScenes releases, the held-out test scene of its fold for the ETH/UCY ones."""

from pathlib import Path

import pytest
import torch

from data.datamodule import load_split
from data.eth_ucy import EthUcySource
from models.constant_velocity import ConstantVelocity
from trainers.metrics import TrajectoryMetrics
from trainers.module import load_predictor
from trainers.release import RELEASE_FORMAT, portable_model_config, release

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"
RELEASES = {
    "agentformer_small_dlow_nuscenes_map": "models.dlow.AgentFormerDLow",
    "trajectron_nuscenes_map": "models.trajectron.Trajectron",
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
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        assert ckpt["release"]["format"] == RELEASE_FORMAT
        assert "python train.py" in ckpt["release"]["command"]
        assert ckpt["hyper_parameters"]["model_config"]["_target_"] == target
        assert not ckpt["hyper_parameters"]["model_config"].get("predictor_ckpt")  # no file of a run dir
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
    with pytest.raises(ValueError, match="model_config"):
        release(ckpt, tmp_path / "out.ckpt", "python train.py", {})


def release_vs_constant_velocity(name: str, batches: list, k: int) -> dict[str, float]:
    """minADE_k of the release and of constant velocity over the same batches (seeded alike)."""
    predictor, _ = load_predictor(PRETRAINED / f"{name}.ckpt")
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
