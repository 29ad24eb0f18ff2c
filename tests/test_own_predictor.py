"""Bring your own predictor (docs/own_predictor.md): the conformance check passes every built-in model and
the worked example, fails one deliberately broken model per problem in words, and the documented commands
(train, attack, robust-train the example of examples/own_predictor.py) run as written."""

from __future__ import annotations

import contextlib
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from data.batch import SceneBatch
from examples.own_predictor import GaussianGRU
from models.agentformer import AgentFormer
from models.base import Prediction, Predictor, agent_frame, check_predictor, from_agent_frame, to_agent_frame
from models.conformance import CHECKS, PredictorContractError, conformance_batch
from models.constant_velocity import ConstantVelocity, last_velocity
from models.dlow import AgentFormerDLow
from models.lstm import LSTMPredictor
from models.trajectron import Trajectron
from tests.helpers import compose_config

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "own_predictor.md"
AF_TINY = dict(d_model=16, ff_dim=32, nhead=2, num_layers=1, z_dim=4, dec_mlp=[16])


@pytest.fixture(scope="module")
def batch() -> SceneBatch:
    return conformance_batch(num_scenes=3)


def failed(problems: list[str]) -> set[str]:
    return {p.split(":", 1)[0] for p in problems}


# --- every built-in model and the example pass -----------------------------------------------------------


def dlow(tmp_path: Path) -> AgentFormerDLow:
    stage1 = AgentFormer(use_map=True, **AF_TINY)
    path = tmp_path / "stage1.ckpt"
    torch.save({"state_dict": {f"predictor.{k}": v for k, v in stage1.state_dict().items()}}, path)
    return AgentFormerDLow(predictor={**AF_TINY, "use_map": True}, predictor_ckpt=str(path), qnet_mlp=[16])


BUILT_IN = {
    "constant_velocity": lambda tmp: ConstantVelocity(),
    "lstm": lambda tmp: LSTMPredictor(hidden=16, latent=4),
    "agentformer": lambda tmp: AgentFormer(use_map=True, **AF_TINY),
    "agentformer_nomap": lambda tmp: AgentFormer(use_map=False, **AF_TINY),
    "agentformer_dlow": dlow,
    "trajectron": lambda tmp: Trajectron(use_map=True),
    "example_gaussian_gru": lambda tmp: GaussianGRU(hidden=16),
}


@pytest.mark.parametrize("name", sorted(BUILT_IN))
def test_built_in_models_keep_the_protocol(name, batch, tmp_path):
    torch.manual_seed(0)
    model = BUILT_IN[name](tmp_path)
    model.train()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    rng = torch.get_rng_state()
    assert check_predictor(model, batch, raise_errors=False) == []
    # the check leaves the predictor and the global RNG as it found them
    assert model.training and all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    assert all(p.grad is None for p in model.parameters())
    assert torch.equal(torch.get_rng_state(), rng)


def test_the_default_batch_is_generated_and_attackable():
    batch = conformance_batch()
    assert batch.batch_size == 4 and batch.maps is not None
    assert check_predictor(ConstantVelocity()) == []  # default batch, raise_errors=True: no problem


# --- one broken model per problem ------------------------------------------------------------------------


class Sound(Predictor):
    """A small predictor that keeps the protocol: constant velocity plus a learned agent-frame correction
    and Gaussian noise. Each broken model below changes one thing."""

    def __init__(self, fut_len: int = 12, num_samples: int = 5) -> None:
        super().__init__()
        self.fut_len, self.default_num_samples = fut_len, num_samples
        self.net = nn.Linear(12, 2 * fut_len)

    def features(self, batch: SceneBatch) -> torch.Tensor:
        frame = agent_frame(batch)
        observed = batch.hist_mask[..., None]
        hist = torch.where(observed, to_agent_frame(batch.hist, *frame), torch.zeros_like(batch.hist))
        return torch.cat([hist / 10, observed.to(hist.dtype)], -1).flatten(2)  # [B, N, 12]

    def trajectories(self, batch: SceneBatch, k: int) -> torch.Tensor:
        """Agent-frame trajectories [B, N, K, T, 2]."""
        x = self.features(batch)
        b, n = x.shape[:2]
        center, cos, sin = agent_frame(batch)
        vel = to_agent_frame(center + last_velocity(batch), center, cos, sin)  # [B, N, 2], agent frame
        t = torch.arange(1, self.fut_len + 1, dtype=x.dtype) * batch.dt
        cv = vel[:, :, None, None] * t[:, None]  # [B, N, 1, T, 2]
        correction = self.net(x).view(b, n, 1, self.fut_len, 2)
        return cv + correction + 0.1 * self.noise(b, n, k)

    def noise(self, b: int, n: int, k: int) -> torch.Tensor:
        return torch.randn(b, n, k, self.fut_len, 2)

    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction:
        k = num_samples or self.default_num_samples
        return Prediction(samples=from_agent_frame(self.trajectories(batch, k), *agent_frame(batch)))

    def loss(self, batch: SceneBatch) -> dict[str, torch.Tensor]:
        fut = to_agent_frame(batch.fut, *agent_frame(batch))
        err = ((self.trajectories(batch, 1)[:, :, 0] - fut) ** 2).sum(-1).mean(-1)  # [B, N]
        real = batch.agent_mask
        return {"loss": torch.where(real, err, torch.zeros_like(err)).sum() / real.sum()}


class WrongShape(Sound):
    def forward(self, batch, num_samples=None):
        return Prediction(
            samples=super().forward(batch, num_samples).samples.transpose(2, 3)
        )  # [B, N, T, K, 2]


class IgnoresK(Sound):
    def forward(self, batch, num_samples=None):
        return super().forward(batch, None)


class UnnormalisedProbs(Sound):
    def forward(self, batch, num_samples=None):
        samples = super().forward(batch, num_samples).samples
        return Prediction(samples=samples, probs=torch.ones(samples.shape[:3]))  # weights, not probabilities


class AgentFrameOutput(Sound):
    def forward(self, batch, num_samples=None):
        return Prediction(samples=self.trajectories(batch, num_samples or self.default_num_samples))


class WorldFrameOutput(Sound):
    def forward(self, batch, num_samples=None):
        return Prediction(
            samples=super().forward(batch, num_samples).samples + batch.origin[:, None, None, None]
        )


class NormalisedOutput(Sound):
    def forward(self, batch, num_samples=None):
        return Prediction(samples=super().forward(batch, num_samples).samples / 10)  # units of 10 m


class NanOnPadding(Sound):
    def features(self, batch):
        x = super().features(batch)
        return x / batch.hist_mask.sum(-1, keepdim=True)  # padded agents: 0 / 0


class DetachedHistory(Sound):
    def forward(self, batch, num_samples=None):
        return super().forward(batch.replace(hist=batch.hist.detach()), num_samples)


class PaddingLeaks(Sound):
    def trajectories(self, batch, k):
        spread = batch.hist[:, :, -1].norm(dim=-1).mean(1)  # over every slot, padded ones too
        return super().trajectories(batch, k) + 0.01 * spread[:, None, None, None, None]


class ReadsUnobserved(Sound):
    def features(self, batch):
        hist = to_agent_frame(batch.hist, *agent_frame(batch))  # the values at unobserved steps too
        return torch.cat([hist / 10, batch.hist_mask[..., None].to(hist.dtype)], -1).flatten(2)


class ReadsFuture(Sound):
    def forward(self, batch, num_samples=None):
        samples = super().forward(batch, num_samples).samples
        return Prediction(samples=samples + 0.1 * (batch.fut - batch.current[:, :, None])[:, :, None])


class NumpyNoise(Sound):
    def noise(self, b, n, k):
        return torch.from_numpy(np.random.standard_normal((b, n, k, self.fut_len, 2)).astype(np.float32))


class WritesIntoBatch(Sound):
    def forward(self, batch, num_samples=None):
        batch.hist_mask[..., -1] |= True  # "the current step is always observed", in place
        return super().forward(batch, num_samples)


class RunningStatistic(Sound):
    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean_speed", torch.zeros(()))

    def forward(self, batch, num_samples=None):
        speed = last_velocity(batch).norm(dim=-1)[batch.agent_mask].mean().detach()
        self.mean_speed.mul_(0.9).add_(0.1 * speed)  # updated in eval mode too
        return super().forward(batch, num_samples)


class TrainModeInForward(Sound):
    def forward(self, batch, num_samples=None):
        self.train()  # "Monte-Carlo dropout"
        return super().forward(batch, num_samples)


class StaleVaryingCache(Sound):
    """Caches every agent's features on entry, the varying ones too."""

    _cached = None

    @contextlib.contextmanager
    def varying_agents(self, batch, varying):
        self._cached = self.features(batch).detach()
        try:
            yield
        finally:
            self._cached = None

    def features(self, batch):
        return self._cached if self._cached is not None else super().features(batch)


class LossNotADict(Sound):
    def loss(self, batch):
        return super().loss(batch)["loss"]


class LossOverPadding(Sound):
    def loss(self, batch):
        fut = to_agent_frame(batch.fut, *agent_frame(batch))
        return {"loss": ((self.trajectories(batch, 1)[:, :, 0] - fut) ** 2).mean()}  # padded agents too


class NotAPredictor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.inner = Sound()

    def forward(self, batch, num_samples=None):
        return self.inner(batch, num_samples)

    def loss(self, batch):
        return self.inner.loss(batch)


# broken model -> (the checks that must fail, words one of the problems must contain)
BROKEN = {
    WrongShape: ({"shape"}, "expected [B, N, K, T, 2]"),
    IgnoresK: ({"shape"}, "num_samples=3"),
    UnnormalisedProbs: ({"shape"}, "probs must sum to 1"),
    AgentFrameOutput: ({"frame"}, "scene frame"),
    WorldFrameOutput: ({"frame"}, "batch.origin"),
    NormalisedOutput: ({"frame"}, "metres"),
    NanOnPadding: ({"finite", "loss"}, "padded agents hold NaN"),
    DetachedHistory: ({"gradient"}, "no gradient reaches batch.hist"),
    PaddingLeaks: ({"padding", "loss"}, "only padded agents' values change"),
    ReadsUnobserved: ({"unobserved", "loss"}, "unobserved history steps"),
    ReadsFuture: ({"future"}, "must not read the future"),
    NumpyNoise: ({"determinism"}, "same torch.manual_seed"),
    WritesIntoBatch: ({"in_place"}, "hist_mask"),
    RunningStatistic: ({"attack"}, "buffers ['mean_speed']"),
    TrainModeInForward: ({"attack"}, "training mode during the attack"),
    StaleVaryingCache: ({"varying_agents"}, "inside varying_agents"),
    LossNotADict: ({"loss"}, "must return a dict"),
    LossOverPadding: ({"loss"}, "loss(batch)['loss'] changes"),
    NotAPredictor: ({"interface"}, "not a models.base.Predictor"),
}


def test_sound_passes(batch):
    torch.manual_seed(0)
    assert check_predictor(Sound(), batch, raise_errors=False) == []


@pytest.mark.parametrize("broken", BROKEN, ids=lambda c: c.__name__)
def test_a_broken_predictor_is_told_what_breaks(broken, batch):
    torch.manual_seed(0)
    checks, words = BROKEN[broken]
    problems = check_predictor(broken(), batch, raise_errors=False)
    assert failed(problems) == checks, problems
    assert any(words in p for p in problems), problems


def test_every_check_has_a_broken_model():
    covered = set().union(*(checks for checks, _ in BROKEN.values()))
    assert covered == set(CHECKS)


def test_all_problems_are_raised_together(batch):
    class TwiceBroken(DetachedHistory, ReadsFuture):
        pass

    with pytest.raises(PredictorContractError) as err:
        check_predictor(TwiceBroken(), batch)
    assert failed(err.value.problems) == {"gradient", "future"}
    assert "TwiceBroken breaks the predictor protocol (2 problems" in str(err.value)


def test_a_crashing_predictor_is_reported_once_per_error(batch):
    class Crashes(Sound):
        def forward(self, batch, num_samples=None):
            raise RuntimeError("my bug")

    problems = check_predictor(Crashes(), batch, raise_errors=False)
    assert len(problems) == 1 and "raised RuntimeError: my bug (so did those of the" in problems[0]


# --- the documented commands, run as written (with small data) -------------------------------------------

SMALL = ["data.num_train=48", "data.num_val=16", "data.num_test=16", "data.batch_size=16", "logger=none"]


def documented_commands() -> list[list[str]]:
    """The `python train.py` / `python eval.py` lines of the doc's first bash block, as argument lists."""
    block = re.search(r"```bash\n(.*?)```", DOC.read_text(), re.S).group(1)
    return [shlex.split(line) for line in block.splitlines() if line.startswith("python ")]


def test_the_doc_shows_three_commands_and_the_readme_links_it():
    commands = documented_commands()
    assert [c[1] for c in commands] == ["train.py", "eval.py", "train.py"]
    assert "model._target_=examples.own_predictor.GaussianGRU" in commands[0]
    assert "regime=benign" in commands[0] and "experiment=rob_ours" in commands[2]
    assert "docs/own_predictor.md" in (REPO / "README.md").read_text()


def as_config(command: list[str], root: Path, extra: list[str]):
    """The composed config of a documented command; its run dir (hydra.run.dir, else the script's name)
    under `root`."""
    script, overrides = command[1], command[2:]
    dirs = [o.split("=", 1)[1] for o in overrides if o.startswith("hydra.run.dir=")]
    run_dir = dirs[0] if dirs else script.removesuffix(".py")
    keep = []
    for o in overrides:
        if o.startswith("hydra."):
            continue
        if o.startswith("ckpt_path="):
            o = f"ckpt_path={root / o.split('=', 1)[1]}"
        keep.append(o)
    name = script.removesuffix(".py")
    return compose_config(name, [*keep, *extra], output_dir=root / run_dir)


@pytest.mark.slow
def test_documented_commands_train_attack_and_robust_train_the_example(tmp_path):
    from eval import evaluate
    from train import train

    benign, attack, robust = documented_commands()
    steps = ["robustness.steps=2", "robustness.max_batches=1"]
    metrics, objs = train(as_config(benign, tmp_path, ["trainer.max_epochs=1", *SMALL, *steps]))
    assert isinstance(objs["module"].predictor, GaussianGRU)
    assert metrics["test/minADE_5"] > 0 and "advdo_opt_init" in objs["robustness"]

    overrides = ["+attack_overrides.search_star.steps=2", "+attack_overrides.opt_init.steps=2"]
    overrides += ["eval.max_batches=1", "eval.figures=0", "eval.progress=false", *SMALL]
    results = evaluate(as_config(attack, tmp_path, overrides))
    assert set(results) == {"none", "search_star", "opt_init"}
    assert results["opt_init"]["attacked"] > 0
    assert results["opt_init"]["minADE_5"] >= results["none"]["minADE_5"] - 1e-6

    rob = ["regime.attack_steps=2", "regime.val_attack_steps=1", "regime.val_batches=1", *SMALL, *steps]
    metrics, objs = train(as_config(robust, tmp_path, rob))
    assert objs["trainer"].current_epoch == 1 and objs["module"].regime.name == "adversarial"
    assert isinstance(objs["module"].predictor, GaussianGRU)
    assert any(k.startswith("train_adversarial/") for k in metrics), sorted(metrics)
    assert metrics["test_adv/advdo_opt_init/minADE_5"] > 0
