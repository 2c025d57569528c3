"""The learning task (Sec. III-D): each tick asks the Mission Graph for a batch of supervised
pixels from randomly selected supervised nodes, and each batch is one learning step on the visual
network: a few shuffled minibatch Adam updates of the weighted reconstruction and prediction
losses, both on supervised pixels, as the paper trains the reconstruction of features *with*
physical labels so that other pixels reconstruct badly.

The batch's context pixels (random pixels of the same nodes) are not trained on: they measure
how much worse unlabelled pixels reconstruct, reported in the status.

Outputs carry the batch's stamp (the graph's data time). ``TrainingStats.rate_hz`` is learning
steps per second of that data time over the last steps, 0 while it has not advanced (e.g. a
replayed, frozen graph); the runner's status reports the wall-clock rate.
"""

from __future__ import annotations

import logging
import math
import secrets
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import torch

from proto import topics as t
from proto.messages import TrainingBatch, TrainingBatchRequest, TrainingStats
from services.inference.visual_network import (
    VisualNetwork,
    network_from_state,
    pixel_reconstruction_error,
    visual_loss,
    weights_message,
)
from services.trainer.checkpoint import CheckpointFile
from shared.rate_limited_log import RateLimitedLog
from shared.service_core import Envelope, HeaderFactory, ServiceCore

log = logging.getLogger(__name__)

RATE_WINDOW_STEPS = 20


def random_run_nonce() -> int:
    """A new run's nonce (ModelWeights.run_nonce): random, so that two runs started apart never
    share one. Below 2**62: each resume adds to it (resumed_run_nonce) and it must stay int64."""
    return secrets.randbits(62)


def resumed_run_nonce(nonce: int) -> int:
    """The nonce of a run resumed from a checkpoint of nonce `nonce`: higher, so inference takes its
    weights though their versions may repeat some the crashed run published after that checkpoint
    (one that could not be written: a full disk); and random, so two trainers resumed from copies of
    one checkpoint are two runs, of which inference serves one instead of alternating."""
    return nonce + 1 + secrets.randbelow(2**31)


class OtherNetwork(ValueError):
    """The checkpoint holds a sound network of other hidden layers than this run's settings ask for:
    refused at start (a typo in PTP_TRAINER_HIDDEN must not set aside what was learned)."""

    def __init__(self, path: Path, held: tuple[int, ...], asked: tuple[int, ...]):
        widths = ",".join(map(str, held))
        super().__init__(
            f"checkpoint {path} holds a network of hidden layers {widths}, this run asks for "
            f"{','.join(map(str, asked))}: set hidden to {widths} (PTP_TRAINER_HIDDEN) to resume it, "
            "or give this run another checkpoint_path"
        )


@dataclass(frozen=True)
class TrainerConfig:
    """What the core needs of the trainer's settings (defaults and meanings: service.Settings)."""

    learning_rate: float
    weight_decay: float
    prediction_weight: float
    batch_nodes: int
    batch_pixels: int
    updates_per_step: int
    hidden: tuple[int, int, int]
    publish_every: int
    checkpoint_every: int
    error_momentum: float
    seed: int


class RunningError:
    """Exponential running mean and std of supervised pixels' reconstruction errors (the WVN
    baseline's statistics); exponential because the network, and so its errors, keep changing."""

    def __init__(self, momentum: float, mean: float = 0.0, second_moment: float = 0.0, seen: bool = False):
        self.momentum, self.mean, self.second_moment, self.seen = momentum, mean, second_moment, seen

    def update(self, errors: torch.Tensor) -> None:
        # Pixels whose error overflows say nothing of the distribution, and would end it for good.
        # In float64 the squares of finite float32 errors cannot overflow.
        e = errors.double()
        e = e[torch.isfinite(e)]
        if not e.numel():
            return
        m, m2 = float(e.mean()), float((e**2).mean())
        a = self.momentum if self.seen else 1.0
        self.mean += a * (m - self.mean)
        self.second_moment += a * (m2 - self.second_moment)
        self.seen = True

    @property
    def std(self) -> float:
        return math.sqrt(max(self.second_moment - self.mean**2, 0.0))


class TrainerCore(ServiceCore):
    name = "trainer"

    def __init__(self, config: TrainerConfig, robot: str, checkpoints: CheckpointFile):
        self.config = config
        self.checkpoints = checkpoints
        self.robot = robot
        self._headers = HeaderFactory(self.name)
        # Skipped minibatches come up to updates_per_step a batch while the cause lasts: a line every 5 s.
        self._log = RateLimitedLog(log)
        self.net: VisualNetwork | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.step_count = 0
        self.version = 0
        self.run_id = 0  # the first batch's stamp, or one past the last run's id at this checkpoint
        self.run_nonce = 0  # drawn when the run starts, raised when it resumes
        self.requests = 0
        self.skipped_updates = 0
        self.checkpoint_failures = 0
        self.supervised_error_stats = RunningError(config.error_momentum)
        self._data_time_ns = 0
        self._stamps: deque[int] = deque(maxlen=RATE_WINDOW_STEPS)
        self._waiting_for = "a first training batch"  # empty while training
        self._unanswered = False
        self._last_losses: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        self._context_error = math.nan
        self._graph_nodes: dict[str, int] = {}  # of the graph the last batch came from, for the status
        self._resume()

    # --- checkpoint ------------------------------------------------------------------------

    def _resume(self) -> None:
        path = self.checkpoints.path
        try:
            state = self.checkpoints.load()
            if state is None:
                return
            net = network_from_state(state["architecture"], state["model"])
            if net.hidden != tuple(self.config.hidden):
                raise OtherNetwork(path, net.hidden, tuple(self.config.hidden))
            # A checkpoint from before `error_seen` was kept had measured errors unless its mean is 0.
            seen = bool(state.get("error_seen", state["error_mean"] != 0.0))
            errors = RunningError(self.config.error_momentum, state["error_mean"], state["error_second_moment"], seen)
            self._build(net)
            self.optimizer.load_state_dict(state["optimizer"])
            # Adam's saved state keeps the old run's lr and weight decay; the settings say this run's.
            for group in self.optimizer.param_groups:
                group["lr"], group["weight_decay"] = self.config.learning_rate, self.config.weight_decay
            counters = state["run_id"], state["step"], state["version"], state["requests"]
            run_nonce = int(state.get("run_nonce", 0))  # 0: a checkpoint from before runs had one
            ahead = int(state.get("versions_ahead", self._versions_ahead(state["step"])))  # older: this run's
        except (OSError, MemoryError, OtherNetwork):  # no verdict on the file: it may be read, or resumed, later
            raise
        except Exception as exc:  # whatever the file holds, the trainer starts and the file is kept
            self.net = self.optimizer = None
            aside = self.checkpoints.set_aside()
            log.error(
                "cannot resume from %s: %s: %s; kept as %s, training starts anew", path, type(exc).__name__, exc, aside
            )
            return
        self.supervised_error_stats = errors
        self.run_id, self.step_count, self.version, self.requests = counters
        self.run_nonce = resumed_run_nonce(run_nonce)
        # Versions published after this checkpoint, before a crash, reached inference with other
        # weights; new ones count on past the most the run that wrote it could publish.
        self.version += ahead
        last = self.checkpoints.last_run_id()
        if last is None or last < self.run_id:  # a checkpoint from before the record was kept
            self.checkpoints.record_run_id(self.run_id)
        # Kept at once: resumed again before its next checkpoint, it must draw above this nonce.
        self._checkpoint_or_count("on resuming")
        log.info("resumed from %s at step %d, weights version %d", path, self.step_count, self.version)

    def checkpoint(self) -> None:
        if self.net is None:
            return
        self.checkpoints.save(
            {
                "architecture": self.net.architecture(),
                "model": self.net.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "step": self.step_count,
                "run_id": self.run_id,
                "run_nonce": self.run_nonce,
                "version": self.version,
                "versions_ahead": self._versions_ahead(self.step_count),
                "requests": self.requests,
                "error_mean": self.supervised_error_stats.mean,
                "error_second_moment": self.supervised_error_stats.second_moment,
                "error_seen": self.supervised_error_stats.seen,
            },
        )

    def _versions_ahead(self, step: int) -> int:
        """The most versions this run can publish after a checkpoint at `step`, before its next."""
        c, p = self.config.checkpoint_every, self.config.publish_every
        return (step // c + 1) * c // p - step // p

    def _build(self, net: VisualNetwork) -> None:
        self.net = net
        self.optimizer = torch.optim.Adam(
            net.parameters(), lr=self.config.learning_rate, weight_decay=self.config.weight_decay
        )

    def _ensure_network(self, feature_dim: int) -> VisualNetwork:
        if self.net is not None and self.net.feature_dim == feature_dim:
            return self.net
        # Built first: features too wide for a network start no run (else each such batch records a new id).
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.seed)
            net = VisualNetwork(feature_dim, self.config.hidden)
        if self.net is not None:
            # The backbone changed: old weights cannot read these features. Versions keep
            # counting up so inference still takes the new weights as newer.
            log.warning(
                "features are %d-dimensional, the network takes %d: starting a new network",
                feature_dim,
                self.net.feature_dim,
            )
        else:
            # A run of its own (a new backbone mid-run keeps counting in it). Its id is the data
            # stamp, unless an earlier run here (its checkpoint perhaps set aside) had that id or a
            # later one: inference tells runs apart by id, so ids never repeat at one checkpoint.
            last = self.checkpoints.last_run_id()
            self.run_id = self._data_time_ns if last is None or self._data_time_ns > last else last + 1
            self.checkpoints.record_run_id(self.run_id)
            # Another trainer (another checkpoint) starting at this stamp takes this id too.
            self.run_nonce = random_run_nonce()
        self._build(net)
        self.supervised_error_stats = RunningError(self.config.error_momentum)
        return self.net

    # --- the loop --------------------------------------------------------------------------

    def tick(self) -> list[Envelope]:
        # A query the previous tick sent and no batch answered means the graph is not serving.
        if self._unanswered:
            self._waiting_for = "a reply from self_supervision"
        self._unanswered = True
        request = TrainingBatchRequest(
            header=self._headers.make(t.TRAINING_BATCH, self._data_time_ns),
            max_pixels=self.config.batch_pixels,
            max_nodes=self.config.batch_nodes,
            seed=self.config.seed + self.requests,
        )
        self.requests += 1
        return [Envelope(t.TRAINING_BATCH, self.robot, request)]

    def source_restarted(self, envelope: Envelope) -> None:
        # The graph's data time started over with its mission: the rate is measured on the new
        # one, and the network goes on learning.
        self._data_time_ns = 0
        self._stamps.clear()

    def step(self, envelope: Envelope) -> list[Envelope]:
        batch = envelope.message
        if not isinstance(batch, TrainingBatch):
            raise TypeError(f"trainer does not read {type(batch).__name__}")
        self._unanswered = False
        self._data_time_ns = max(self._data_time_ns, batch.header.stamp_ns)
        self._graph_nodes = {"graph_nodes": batch.node_count, "graph_supervised_nodes": batch.supervised_node_count}
        if batch.features.shape[0] == 0:
            self._waiting_for = "supervised pixels in the Mission Graph"
            return []
        self._waiting_for = ""
        features = torch.from_numpy(batch.features.to_numpy().copy())
        labels = torch.from_numpy(batch.labels.to_numpy().copy())
        context = torch.from_numpy(batch.context_features.to_numpy().copy())
        net = self._ensure_network(features.shape[1])

        net.train()
        generator = torch.Generator().manual_seed(self.config.seed + self.step_count)
        order = torch.randperm(features.shape[0], generator=generator)
        losses, applied = torch.zeros(3), 0
        # tensor_split, not chunk: chunk(16) of 17 pixels makes 9 pieces.
        for chunk in order.tensor_split(min(self.config.updates_per_step, features.shape[0])):
            terms = visual_loss(
                net(features[chunk]), features[chunk], labels[chunk], prediction_weight=self.config.prediction_weight
            )
            if not torch.isfinite(terms[0]):  # one such update would poison the weights for good
                self.skipped_updates += 1
                self._log.warning(
                    "non-finite loss", f"non-finite loss on a minibatch of step {self.step_count + 1}: update skipped"
                )
                continue
            self.optimizer.zero_grad(set_to_none=True)
            terms[0].backward()
            self.optimizer.step()
            losses += torch.stack([term.detach() for term in terms]) * chunk.numel()
            applied += chunk.numel()
        if not applied:
            self._waiting_for = "minibatches with a finite loss"
            return []  # no update: not a step
        self.step_count += 1
        # The step's losses: each applied minibatch's, weighted by its pixels, as it was updated on.
        self._last_losses = tuple((losses / applied).tolist())
        self._measure_errors(features, context)

        stamp = batch.header.stamp_ns
        self._stamps.append(stamp)
        publish = self.step_count % self.config.publish_every == 0
        if publish:  # before the stats, which name the version this step leaves inference
            self.version += 1
        out = [
            Envelope(
                t.TRAINING_STATS,
                self.robot,
                TrainingStats(
                    header=self._headers.make(t.TRAINING_STATS, stamp),
                    step=self.step_count,
                    loss_total=self._last_losses[0],
                    loss_reconstruction=self._last_losses[1],
                    loss_prediction=self._last_losses[2],
                    rate_hz=self.rate_hz(),
                    model_version=self.version,
                    batch_pixels=int(features.shape[0]),
                ),
            )
        ]
        if publish:
            out.append(
                Envelope(
                    t.WEIGHTS,
                    self.robot,
                    weights_message(
                        net,
                        run_id=self.run_id,
                        run_nonce=self.run_nonce,
                        version=self.version,
                        step=self.step_count,
                        supervised_error_mean=self.supervised_error_stats.mean,
                        supervised_error_std=self.supervised_error_stats.std,
                        header=self._headers.make(t.WEIGHTS, stamp),
                    ),
                )
            )
        if self.step_count % self.config.checkpoint_every == 0:
            self._checkpoint_or_count(f"at step {self.step_count}")
        return out

    def _checkpoint_or_count(self, when: str, then: str = "training goes on") -> None:
        """A checkpoint that cannot be written (a full disk) is counted and said, not raised: this
        step's weights and stats still go out, and a closing service still closes its session."""
        try:
            self.checkpoint()
        except OSError as exc:
            self.checkpoint_failures += 1
            log.error("checkpoint %s not written (%s): %s", when, exc, then)

    @torch.no_grad()
    def _measure_errors(self, features: torch.Tensor, context: torch.Tensor) -> None:
        """Per-pixel reconstruction error of the updated network: supervised pixels feed the
        running statistics, context pixels the monitoring figure."""
        self.net.eval()
        self.supervised_error_stats.update(pixel_reconstruction_error(self.net(features)[0], features))
        if context.shape[0]:
            self._context_error = float(pixel_reconstruction_error(self.net(context)[0], context).mean())

    def rate_hz(self) -> float:
        if len(self._stamps) < 2 or self._stamps[-1] <= self._stamps[0]:
            return 0.0
        return (len(self._stamps) - 1) / ((self._stamps[-1] - self._stamps[0]) * 1e-9)

    # --- status ----------------------------------------------------------------------------

    def state(self) -> str:
        return "waiting" if self._waiting_for else "running"

    def status_detail(self) -> dict[str, float | int | str]:
        detail: dict[str, float | int | str] = {
            "step": self.step_count,
            "model_version": self.version,
            "skipped_updates": self.skipped_updates,
            "checkpoint_failures": self.checkpoint_failures,
            "supervised_error_mean": self.supervised_error_stats.mean,
            "supervised_error_std": self.supervised_error_stats.std,
        }
        detail.update(self._graph_nodes)
        if self._waiting_for:
            detail["waiting_for"] = self._waiting_for
        if self.step_count:
            detail.update(loss_total=self._last_losses[0], context_error=self._context_error)
        return detail

    def close(self) -> None:
        self._checkpoint_or_count("on close", f"a resume starts from the last one written, not step {self.step_count}")
