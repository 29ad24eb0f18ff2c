"""Does a predictor keep the predictor protocol? `check_predictor(predictor, batch)` (docs/own_predictor.md).

Every check runs, whatever the others found; each problem is one sentence that starts with the name of
its check (`CHECKS`), says what was seen and what the framework needs instead:

- `interface`: a `models.base.Predictor` (an `nn.Module` with `default_num_samples`, `varying_agents`,
  `trainable`).
- `shape`: `forward(batch, num_samples)` returns a `Prediction` whose `samples` are [B, N, K, T, 2] floats
  for num_samples=None (the default K), the default K given explicitly and another K (which a model
  may refuse with a ValueError, never ignore); `probs`, where given, [B, N, K], >= 0, summing to 1.
- `finite`: no NaN / inf, on real agents and on padded ones.
- `frame`: the first predicted step lies near each agent's current position (the scene frame and metres
  of `batch.fut`), also with the scene moved 100 m; predictions do not depend on `batch.origin`.
- `gradient`: in an attack's setting (eval mode, parameters frozen), the gradient of the real agents'
  samples reaches `batch.hist` of every scored agent, finite.
- `padding`: the real agents' predictions (and the loss) do not change when padded agents' values change.
- `unobserved`: nor when the values at unobserved history steps (`hist_mask` false) change.
- `future`: `forward` does not read `batch.fut` / `batch.fut_mask`.
- `determinism`: two calls under the same `torch.manual_seed` give the same samples.
- `in_place`: no call writes into the batch's tensors.
- `varying_agents`: (an overridden hook only) predictions inside the hook equal those outside it.
- `attack`: a real AdvDO Opt-init attack (a few steps) leaves the parameters, buffers, `.grad`s,
  `requires_grad` flags and train/eval modes as they were, and the predictor stays in eval mode inside it.
- `loss`: (trainable predictors) `loss(batch)` returns a dict with a finite scalar `loss` whose gradient
  reaches the parameters, finite.

The batch the checks use is the given one (default: `conformance_batch`, a few generated scenes) with two
padded agent slots appended and, in scenes with three or more agents, the oldest history step of the last
agent marked unobserved. The checks leave the predictor as they found it (weights, buffers, gradients,
modes) and the global RNG untouched; a few seconds on the default batch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterator

import torch
from lightning.pytorch.utilities.seed import isolate_rng
from torch import Tensor, nn

from data.batch import SceneBatch, rotate_points
from models.base import Predictor

CHECKS = (
    "interface",
    "shape",
    "finite",
    "frame",
    "gradient",
    "padding",
    "unobserved",
    "future",
    "determinism",
    "in_place",
    "varying_agents",
    "attack",
    "loss",
)
TOL = 1e-3  # metres: predictions that must not change may differ by this much (float noise)
SHIFT = 100.0  # metres the frame check moves the scene by
ORIGIN_SHIFT = 1000.0  # metres the origin check moves the (unused) world origin by
# a first predicted step farther than FRAME_SLACK + FRAME_STEPS x the agent's largest observed step from
# its current position is "far"; the frame check fails when more than FRAME_SHARE of the real agents are
FRAME_SLACK, FRAME_STEPS, FRAME_SHARE = 10.0, 3.0, 0.2


class PredictorContractError(ValueError):
    """A predictor breaks the protocol; `problems` lists every problem found, in words."""

    def __init__(self, name: str, problems: list[str]) -> None:
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(
            f"{name} breaks the predictor protocol ({len(self.problems)} problems; docs/own_predictor.md):\n"
            f"{lines}"
        )


class _Skip(Exception):
    """A check cannot run (its input failed an earlier check, which reported it)."""


def conformance_batch(
    hist_len: int = 4,
    fut_len: int = 12,
    dt: float = 0.5,
    num_scenes: int = 4,
    seed: int = 0,
    use_maps: bool = True,
) -> SceneBatch:
    """`num_scenes` scenes of the built-in generator (2-15 vehicles each, with maps): padded, attackable."""
    from data.datamodule import load_split
    from data.synthetic import SyntheticSource

    scenes = {"train": 0, "val": 0, "test": num_scenes}
    source = SyntheticSource(scenes, seed=seed, hist_len=hist_len, fut_len=fut_len, dt=dt, use_maps=use_maps)
    dataset = load_split(source, "test", None)
    return dataset.collate(list(range(len(dataset))))


def check_predictor(
    predictor: nn.Module,
    batch: SceneBatch | None = None,
    *,
    num_samples: int | None = None,
    attack_steps: int = 2,
    seed: int = 0,
    raise_errors: bool = True,
) -> list[str]:
    """Run every check on `predictor` (module docstring); the problems found, each in words.

    `batch`: scenes in the predictor's setting (its history / future lengths and dt; default:
    `conformance_batch()`, the generator's nuScenes setting). With `raise_errors` (the default) any
    problem raises `PredictorContractError` listing all of them; otherwise the list is returned (empty:
    the predictor passes).
    """
    name = type(predictor).__name__
    problems: list[str] = []
    if not isinstance(predictor, nn.Module):
        problems.append(f"interface: {name} is not a torch.nn.Module; subclass models.base.Predictor")
        if raise_errors:
            raise PredictorContractError(name, problems)
        return problems
    if batch is None:
        batch = conformance_batch()
    device = next((t.device for t in (*predictor.parameters(), *predictor.buffers())), batch.device)
    checker = _Checker(predictor, _prepared(batch.to(device)), num_samples, attack_steps, seed)
    raised: dict[str, list[str]] = {}  # error message -> the checks whose calls raised it
    with checker.restored():
        for check in CHECKS:
            try:
                problems += [f"{check}: {p}" for p in getattr(checker, f"check_{check}")()]
            except _Skip:
                pass
            except Exception as err:  # noqa: BLE001 - a crashing predictor is a finding, reported in words
                raised.setdefault(f"{type(err).__name__}: {err}", []).append(check)
    for message, checks in raised.items():
        also = f" (so did those of the {', '.join(checks[1:])} checks)" if len(checks) > 1 else ""
        problems.append(f"{checks[0]}: the check's calls raised {message}{also}")
    if problems and raise_errors:
        raise PredictorContractError(name, problems)
    return problems


# ----------------------------------------------------------------------------------- batch variants


def _pad_agents(x: Tensor, extra: int, value: float | bool | int) -> Tensor:
    pad = x.new_full((x.shape[0], extra, *x.shape[2:]), value)
    return torch.cat([x, pad], dim=1)


def _prepared(batch: SceneBatch, extra: int = 2) -> SceneBatch:
    """`batch` with `extra` padded agent slots (finite values, masks false) and, in scenes with >= 3 real
    agents, the oldest history step of the last real agent unobserved (H >= 3)."""
    changes = {
        "hist": _pad_agents(batch.hist, extra, 0.0),
        "hist_mask": _pad_agents(batch.hist_mask, extra, False),
        "fut": _pad_agents(batch.fut, extra, 0.0),
        "fut_mask": _pad_agents(batch.fut_mask, extra, False),
        "agent_mask": _pad_agents(batch.agent_mask, extra, False),
        "pred_mask": _pad_agents(batch.pred_mask, extra, False),
        "heading": _pad_agents(batch.heading, extra, 0.0),
        "agent_type": _pad_agents(batch.agent_type, extra, 0),
    }
    if batch.agent_id is not None:
        changes["agent_id"] = _pad_agents(batch.agent_id, extra, -1)
    if batch.dense is not None:
        changes["dense"] = dataclasses.replace(
            batch.dense, states=_pad_agents(batch.dense.states, extra, 0.0)
        )
    if batch.hist_len >= 3:
        count = batch.agent_mask.sum(1)
        rows = (count >= 3).nonzero().flatten()
        mask = changes["hist_mask"].clone()
        mask[rows, count[rows] - 1, 0] = False
        changes["hist_mask"] = mask
    return batch.replace(**changes)


def _translated(batch: SceneBatch, shift: Tensor) -> SceneBatch:
    """The same scenes in a scene frame moved by -shift [2] (every position + shift, world unchanged)."""
    shift = shift.to(batch.hist)
    changes: dict = {"hist": batch.hist + shift, "fut": batch.fut + shift, "origin": batch.origin - shift}
    if batch.maps is not None:
        maps = batch.maps
        back = shift.expand_as(maps.corner)
        if maps.rotation is not None:
            back = rotate_points(back, -maps.rotation.to(back.dtype))
        changes["maps"] = dataclasses.replace(maps, corner=maps.corner + back.to(maps.corner.dtype))
    if batch.dense is not None:
        states = batch.dense.states.clone()
        states[..., :2] += shift.to(states.dtype)
        changes["dense"] = dataclasses.replace(batch.dense, states=states)
    return batch.replace(**changes)


def _garbled(batch: SceneBatch, seed: int, padded: bool = True, unobserved: bool = True) -> SceneBatch:
    """Other finite values where the masks say nothing is real: padded agents (positions, headings, types,
    futures) and / or the unobserved history steps of real agents."""
    g = torch.Generator().manual_seed(seed)
    pad = ~batch.agent_mask if padded else torch.zeros_like(batch.agent_mask)
    hidden = pad[..., None].expand_as(batch.hist_mask)
    if unobserved:
        hidden = hidden | (~batch.hist_mask & batch.agent_mask[..., None])

    def noise(x: Tensor) -> Tensor:
        return (torch.rand(x.shape, generator=g) * 80 - 40).to(x)

    hist = torch.where(hidden[..., None], batch.hist + noise(batch.hist), batch.hist)
    heading = torch.where(hidden, batch.heading + noise(batch.heading), batch.heading)
    fut = torch.where(pad[..., None, None], batch.fut + noise(batch.fut), batch.fut)
    agent_type = torch.where(pad, 1 - batch.agent_type.clamp(0, 1), batch.agent_type)
    return batch.replace(hist=hist, heading=heading, fut=fut, agent_type=agent_type)


def _fields(batch: SceneBatch) -> dict[str, Tensor]:
    out = {
        f.name: getattr(batch, f.name)
        for f in dataclasses.fields(batch)
        if isinstance(getattr(batch, f.name), Tensor)
    }
    if batch.maps is not None:
        out |= {"maps.image": batch.maps.image, "maps.corner": batch.maps.corner}
    if batch.dense is not None:
        out["dense.states"] = batch.dense.states
    return out


def _max_diff(a: Tensor, b: Tensor, mask: Tensor) -> float:
    """Largest |a - b| over the agents in mask [B, N] (a, b [B, N, ...]); inf where either is non-finite."""
    d = (a - b).abs().flatten(2).amax(-1)
    d = torch.where(torch.isfinite(d), d, torch.full_like(d, math.inf))
    return float(torch.where(mask, d, torch.zeros_like(d)).amax()) if bool(mask.any()) else 0.0


# ----------------------------------------------------------------------------------------- checks


class _Checker:
    def __init__(
        self, predictor: nn.Module, batch: SceneBatch, num_samples: int | None, attack_steps: int, seed: int
    ) -> None:
        self.predictor, self.batch, self.seed = predictor, batch, seed
        self.k = num_samples or getattr(predictor, "default_num_samples", None) or 5
        self.attack_steps = attack_steps
        self.real = batch.agent_mask
        self.written: list[str] = []  # batch fields some call wrote into (check_in_place reports them)
        self._clean: Tensor | None = None

    # -- plumbing

    @contextlib.contextmanager
    def restored(self) -> Iterator[None]:
        """Weights, buffers, gradients, requires_grad flags, modes and the global RNG as they were."""
        p = self.predictor
        state = {k: v.detach().clone() for k, v in p.state_dict().items()}
        grads = [(q, None if q.grad is None else q.grad.clone()) for q in p.parameters()]
        flags = [(q, q.requires_grad) for q in p.parameters()]
        modes = [(m, m.training) for m in p.modules()]
        try:
            with isolate_rng():
                yield
        finally:
            with torch.no_grad():
                p.load_state_dict(state)
            for q, g in grads:
                q.grad = g
            for q, f in flags:
                q.requires_grad_(f)
            for m, mode in modes:
                m.training = mode

    def call(
        self, fn: Callable[[], object], batch: SceneBatch, seed: int | None = None, isolate: bool = True
    ):
        """`fn()` under a fixed seed, noting any write into `batch`'s tensors. `isolate`: every generator
        (torch, numpy, random) as it was afterwards; else only torch's is seeded and the others run on."""
        before = {k: v.detach().clone() for k, v in _fields(batch).items()}
        with isolate_rng() if isolate else contextlib.nullcontext():
            torch.manual_seed(self.seed if seed is None else seed)
            out = fn()
        for key, value in _fields(batch).items():
            if not torch.equal(value.detach(), before[key]) and key not in self.written:
                self.written.append(key)
        return out

    def predict(
        self, batch: SceneBatch, k: int | None = None, seed: int | None = None, isolate: bool = True
    ) -> Tensor:
        """Samples [B, N, K, T, 2] in eval mode without grad; _Skip if their shape is wrong."""
        self.predictor.eval()
        with torch.no_grad():
            out = self.call(lambda: self.predictor(batch, num_samples=k or self.k), batch, seed, isolate)
        samples = getattr(out, "samples", None)
        if not isinstance(samples, Tensor) or tuple(samples.shape) != self.expected(batch, k or self.k):
            raise _Skip
        return samples

    def expected(self, batch: SceneBatch, k: int) -> tuple[int, ...]:
        return (batch.batch_size, batch.num_agents, k, batch.fut_len, 2)

    @property
    def clean(self) -> Tensor:
        if self._clean is None:
            self._clean = self.predict(self.batch)
        return self._clean

    def overrides(self, hook: str) -> bool:
        impl = getattr(type(self.predictor), hook, None)
        return impl is not None and impl is not getattr(Predictor, hook, None)

    # -- the checks, in CHECKS order; each returns its problems

    def check_interface(self) -> list[str]:
        p, out = self.predictor, []
        if not isinstance(p, Predictor):
            out.append(
                f"{type(p).__name__} is not a models.base.Predictor; subclass it (the framework reads "
                "default_num_samples, varying_agents and trainable)"
            )
        k = getattr(p, "default_num_samples", None)
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            out.append(f"default_num_samples must be a positive int (the K metrics use), got {k!r}")
        return out

    def check_shape(self) -> list[str]:
        b, out = self.batch, []
        other = 3 if self.k != 3 else 2
        self.predictor.eval()
        calls = ((None, f"num_samples=None (default K = {self.k})"), (self.k, f"num_samples={self.k}"))
        for k, label in (*calls, (other, f"num_samples={other}")):
            try:
                with torch.no_grad():
                    pred = self.call(lambda k=k: self.predictor(b, num_samples=k), b)
            except (ValueError, NotImplementedError):
                if k != other:
                    raise
                continue  # a model with a fixed K (AgentFormer DLow) may refuse another one, in words
            samples = getattr(pred, "samples", None)
            if not isinstance(samples, Tensor):
                out.append(
                    f"forward(batch, {label}) returned {type(pred).__name__}; it must return "
                    "models.base.Prediction(samples=...)"
                )
                continue
            want = self.expected(b, k or self.k)
            if tuple(samples.shape) != want:
                out.append(
                    f"forward(batch, {label}) gave samples of shape {tuple(samples.shape)}; expected "
                    f"[B, N, K, T, 2] = {want} (N counts padded agents, T = batch.fut_len)"
                )
                continue
            if not samples.is_floating_point() or samples.device != b.device:
                out.append(
                    f"samples must be floats on the batch's device ({b.device}), got {samples.dtype} on "
                    f"{samples.device}"
                )
            probs = getattr(pred, "probs", None)
            if probs is not None:
                out += self._probs(probs, want[:3], label)
        return out

    def _probs(self, probs: Tensor, want: tuple[int, ...], label: str) -> list[str]:
        if tuple(probs.shape) != want:
            return [f"forward(batch, {label}) gave probs of shape {tuple(probs.shape)}; expected {want}"]
        real = probs[self.real]
        if bool((real < 0).any()) or not bool(torch.isfinite(real).all()):
            return ["probs of real agents must be finite and >= 0"]
        total = real.sum(-1)
        if bool(((total - 1).abs() > 1e-3).any()):
            return [
                f"probs must sum to 1 over K for real agents; sums range {float(total.min()):.3f} .. "
                f"{float(total.max()):.3f}"
            ]
        return []

    def check_finite(self) -> list[str]:
        finite = torch.isfinite(self.clean).flatten(2).all(-1)  # [B, N]
        out = []
        bad_real = int((self.real & ~finite).sum())
        bad_pad = int((~self.real & ~finite).sum())
        if bad_real:
            out.append(f"samples of {bad_real} of {int(self.real.sum())} real agents hold NaN or inf")
        if bad_pad:
            out.append(
                f"samples of {bad_pad} of {int((~self.real).sum())} padded agents hold NaN or inf (padding "
                "is masked, but a NaN poisons sums and gradients: compute with torch.where or clamp "
                "denominators, e.g. the count of observed steps, so padded agents stay finite)"
            )
        return out

    def check_frame(self) -> list[str]:
        b, out = self.batch, []
        for shift, where in ((0.0, "the batch"), (SHIFT, f"the batch moved {SHIFT:.0f} m")):
            moved = _translated(b, torch.tensor([shift, shift])) if shift else b
            samples = self.clean if not shift else self.predict(moved)
            first = (samples[:, :, :, 0] - moved.current[:, :, None]).norm(dim=-1).amin(-1)  # [B, N]
            steps = (b.hist[:, :, 1:] - b.hist[:, :, :-1]).norm(dim=-1)
            seen = b.hist_mask[:, :, 1:] & b.hist_mask[:, :, :-1]
            step = torch.where(seen, steps, torch.zeros_like(steps)).amax(-1)
            allowed = FRAME_SLACK + FRAME_STEPS * step
            far = self.real & ~(first <= allowed)
            if float(far.sum()) > FRAME_SHARE * float(self.real.sum()):
                median = float(first[self.real].median())
                out.append(
                    f"on {where}, the first predicted step of {int(far.sum())} of {int(self.real.sum())} "
                    f"real agents lies farther from the agent's current position than "
                    f"{FRAME_SLACK:.0f} m + {FRAME_STEPS:.0f} x its largest observed step (median "
                    f"{median:.1f} m): samples must be absolute positions in the scene frame and metres of "
                    "batch.fut (not offsets, an agent frame, normalised units or world coordinates)"
                    + (", and a scene frame may sit anywhere" if shift else "")
                )
        moved = b.replace(origin=b.origin + ORIGIN_SHIFT)
        diff = _max_diff(self.predict(moved), self.clean, self.real)
        if diff > TOL:
            out.append(
                f"predictions change by {diff:.3g} m when batch.origin (the world position of the scene "
                "frame) changes: predict in the scene frame, never add or read the origin"
            )
        return out

    def check_gradient(self) -> list[str]:
        from advdo.scenes import attack_mode

        self.clean  # noqa: B018 - skipped (not crashed) when the samples' shape is wrong
        b = self.batch
        hist = b.hist.detach().clone().requires_grad_(True)
        heading = b.heading.detach().clone().requires_grad_(True)
        attacked = b.replace(hist=hist, heading=heading)

        def run():
            samples = self.predictor(attacked, num_samples=self.k).samples
            if tuple(samples.shape) != self.expected(b, self.k):
                raise _Skip
            if not samples.requires_grad:
                return None
            objective = torch.where(self.real[..., None, None, None], samples, torch.zeros_like(samples))
            return torch.autograd.grad(objective.sum(), hist, allow_unused=True)[0]

        with attack_mode(self.predictor, self.seed):
            grad = self.call(run, attacked)
        if grad is None:
            return [
                "no gradient reaches batch.hist in eval mode with frozen parameters (as in an attack): "
                "forward detaches the history, runs it through numpy / .item() / torch.no_grad, or "
                "builds features outside autograd; the attacks need d samples / d batch.hist"
            ]
        if not bool(torch.isfinite(grad).all()):
            pad = not bool(torch.isfinite(grad[self.real]).all())
            return [
                "the gradient w.r.t. batch.hist holds NaN or inf"
                + (" (on real agents)" if pad else " (on padded agents or unobserved steps)")
                + ": a masked-out NaN still poisons backward; keep padded values finite with torch.where "
                "before dividing, taking roots or norms"
            ]
        scored = b.pred_mask & (b.hist_mask.sum(-1) >= 2)
        reached = grad.abs().flatten(2).sum(-1) > 0
        missing = int((scored & ~reached).sum())
        if missing:
            return [
                f"no gradient reaches the history of {missing} of {int(scored.sum())} scored agents: the "
                "attacks move a scored agent's history and need its effect on the predictions"
            ]
        return []

    def check_padding(self) -> list[str]:
        garbled = _garbled(self.batch, self.seed, unobserved=False)
        diff = _max_diff(self.predict(garbled), self.clean, self.real)
        if diff > TOL:
            return [
                f"real agents' predictions change by {diff:.3g} m when only padded agents' values change: "
                "leave padded agents (agent_mask false) out of every normalisation, pooling, attention and "
                "interaction, with masks, not by their values"
            ]
        return []

    def check_unobserved(self) -> list[str]:
        if not bool((~self.batch.hist_mask & self.real[..., None]).any()):
            return []
        garbled = _garbled(self.batch, self.seed, padded=False)
        diff = _max_diff(self.predict(garbled), self.clean, self.real)
        if diff > TOL:
            return [
                f"real agents' predictions change by {diff:.3g} m when only the values at unobserved "
                "history steps (hist_mask false) change: their values are unspecified (finite); replace "
                "them with torch.where(hist_mask, ...) before use"
            ]
        return []

    def check_future(self) -> list[str]:
        b = self.batch
        g = torch.Generator().manual_seed(self.seed + 1)
        fut = b.fut + (torch.rand(b.fut.shape, generator=g) * 20 - 10).to(b.fut)
        changed = b.replace(fut=fut, fut_mask=torch.zeros_like(b.fut_mask))
        diff = _max_diff(self.predict(changed), self.clean, self.real)
        if diff > TOL:
            return [
                f"predictions change by {diff:.3g} m when batch.fut / batch.fut_mask change: forward must "
                "not read the future (only loss() may)"
            ]
        return []

    def check_determinism(self) -> list[str]:
        # one call after another, only torch seeded in between (numpy's and random's generators run on)
        first = self.predict(self.batch, isolate=False)
        diff = _max_diff(self.predict(self.batch, isolate=False), first, self.real)
        if diff > TOL:
            return [
                f"two forward calls under the same torch.manual_seed differ by {diff:.3g} m: draw random "
                "numbers from torch's global generator (torch.randn, ...), not numpy, random or a "
                "generator of your own; the framework seeds every evaluation and attack"
            ]
        return []

    def check_in_place(self) -> list[str]:
        # the other checks ran first: every call they made was watched
        if not self.written:
            return []
        return [
            f"a call wrote into the batch's {', '.join(self.written)}: batches are immutable (attacks "
            "reuse them); derive new tensors or batch.replace(...), never modify in place"
        ]

    def check_varying_agents(self) -> list[str]:
        if not self.overrides("varying_agents"):
            return []
        b = self.batch
        # one varying agent per scene, the first real one: its history bends (up to 0.5 m at the current step)
        first = self.real & (self.real.cumsum(1) == 1)
        bend = torch.linspace(0.0, 0.5, b.hist_len, device=b.device, dtype=b.hist.dtype)[:, None]
        hist = torch.where(
            first[..., None, None], b.hist + bend * torch.tensor([1.0, -0.6]).to(b.hist), b.hist
        )
        moved = b.replace(hist=hist)
        outside = self.predict(moved)
        self.predictor.eval()
        with self.predictor.varying_agents(b, first):
            inside = self.predict(moved)
        diff = _max_diff(inside, outside, self.real)
        if diff > TOL:
            return [
                f"predictions inside varying_agents(batch, varying) differ from those outside by {diff:.3g} "
                "m when only the varying agents change: what the hook caches may depend only on the "
                "other agents"
            ]
        return []

    def check_attack(self) -> list[str]:
        from advdo.advdo import AdvDO

        self.clean  # noqa: B018 - skipped (not crashed) when the samples' shape is wrong
        p, out = self.predictor, []
        p.train()  # the attack must put it in eval mode and give back training mode
        state = {k: v.detach().clone() for k, v in p.state_dict().items()}
        grads = {n: None if q.grad is None else q.grad.clone() for n, q in p.named_parameters()}
        flags = {n: q.requires_grad for n, q in p.named_parameters()}
        modes = {n: m.training for n, m in p.named_modules()}
        training: set[str] = set()

        def watch(module, args, output):
            training.update(n or "(the predictor)" for n, m in module.named_modules() if m.training)

        handle = p.register_forward_hook(watch)
        try:
            attack = AdvDO(mode="opt_init", steps=self.attack_steps, num_samples=self.k, seed=self.seed)
            result = self.call(lambda: attack(p, self.batch), self.batch)
        finally:
            handle.remove()
        if not bool(result.attacked.any()):
            out.append(
                "the attack found no scene to attack in this batch (it needs scenes with >= 2 scored agents "
                "and one observed at every history step moving >= 1 m/s); pass a batch that has one"
            )
        if not bool(torch.isfinite(result.batch.hist).all()):
            out.append("the attacked history holds NaN or inf (the predictor's gradient is not finite)")
        changed = sorted(k for k, v in p.state_dict().items() if not torch.equal(v, state[k]))
        if changed:
            out.append(
                f"the attack changed the predictor's parameters or buffers {changed[:5]}: forward must not "
                "update state (running statistics, counters, caches in buffers), at least not in eval mode"
            )
        touched = sorted(
            n
            for n, q in p.named_parameters()
            if (q.grad is None) != (grads[n] is None)
            or (q.grad is not None and not torch.equal(q.grad, grads[n]))
        )
        if touched:
            out.append(
                f"the attack left gradients in .grad of {touched[:5]}: forward must not turn requires_grad "
                "back on; an attack differentiates only its perturbation"
            )
        if training:
            out.append(
                f"modules {sorted(training)[:5]} were in training mode during the attack's forward calls: "
                "forward must not call .train() (attacks run the predictor in eval mode)"
            )
        flipped = [n for n, q in p.named_parameters() if q.requires_grad != flags[n]]
        flipped += [n or "(the predictor)" for n, m in p.named_modules() if m.training != modes.get(n)]
        if flipped:
            out.append(f"after the attack, requires_grad or train/eval mode differ on {flipped[:5]}")
        return out

    def check_loss(self) -> list[str]:
        p, b = self.predictor, self.batch
        if not getattr(p, "trainable", any(q.requires_grad for q in p.parameters())):
            return []
        if not callable(getattr(p, "loss", None)):
            return ["the predictor has trainable parameters but no loss(batch) method (train.py needs it)"]
        state = {k: v.detach().clone() for k, v in p.state_dict().items()}
        p.train()
        p.zero_grad(set_to_none=True)
        try:
            losses = self.call(lambda: p.loss(b), b)
        except NotImplementedError:
            return [
                "the predictor has trainable parameters but loss(batch) is not implemented (train.py needs "
                "it)"
            ]
        if not isinstance(losses, dict) or "loss" not in losses:
            keys = list(losses) if isinstance(losses, dict) else type(losses).__name__
            return [f"loss(batch) must return a dict with a 'loss' entry (the optimised one), got {keys}"]
        loss = losses["loss"]
        if not isinstance(loss, Tensor) or loss.numel() != 1:
            return [f"loss(batch)['loss'] must be a scalar tensor, got {getattr(loss, 'shape', type(loss))}"]
        if not bool(torch.isfinite(loss).all()):
            return [
                f"loss(batch)['loss'] is {float(loss.detach())} (padded agents or unobserved steps in it?)"
            ]
        out = []
        if not loss.requires_grad:
            out.append("loss(batch)['loss'] has no gradient (computed without autograd?)")
        else:
            self.call(loss.backward, b)
            grads = [q.grad for q in p.parameters() if q.requires_grad]
            if not all(g is None or bool(torch.isfinite(g).all()) for g in grads):
                out.append(
                    "the gradient of loss(batch)['loss'] w.r.t. the parameters holds NaN or inf (a NaN of "
                    "padded agents masked out of the loss with torch.where still poisons backward)"
                )
            elif not any(g is not None and bool(g.abs().sum() > 0) for g in grads):
                out.append("the gradient of loss(batch)['loss'] reaches no trainable parameter")
        p.zero_grad(set_to_none=True)
        with torch.no_grad():
            p.load_state_dict(state)  # a loss may advance counters (annealing); the second one starts alike
        garbled = _garbled(b, self.seed)
        with torch.no_grad():
            again = self.call(lambda: p.loss(garbled), garbled)["loss"]
            p.load_state_dict(state)
        diff = abs(float(again) - float(loss.detach()))
        if not diff <= 1e-4 * max(1.0, abs(float(loss.detach()))):
            out.append(
                f"loss(batch)['loss'] changes by {diff:.3g} when only padded agents' values or unobserved "
                "history steps change: mask them with torch.where (agent_mask, hist_mask, fut_mask)"
            )
        return out
