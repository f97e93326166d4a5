"""Free-Geometry (Dai et al., arXiv 2604.14048) as an :class:`~selfgeom.tta.objectives.Objective`.

A frozen full-view *teacher* (the model with its LoRA switched off, no gradients) sees every view
of a sample; the LoRA *student* sees a masked subset. Both are compared on the patch tokens of
their shared views, taken at the output of the model's token module (sg-tiny: the last global
attention block, before the final norm; :func:`token_spec`).

What we implement per iteration ``t`` (facts from hiteacherIamhumble/Free-Geometry's DA3 trainer,
code our own):

- Sample: ``V = min(num_views, N)`` distinct views drawn with ``numpy.random.default_rng([seed, t])``;
  the first drawn is the reference (model view 0), the rest ascending. The student sees the sample
  positions ``floor(i V / k)``, ``i < k``, ``k = round((1 - mask_rate) V)`` (8 views at 0.5: 0, 2,
  4, 6, the public indices); the other positions are teacher-only.
- Patch loss on every student patch token ``s`` and its teacher token ``t``:
  ``huber_weight * SmoothL1_beta(s, t) + cosine_weight * (1 - cos(s, t))``; ``1 - cos`` is
  evaluated as ``|n(s) - n(t)|^2 / 2`` (``n`` = unit vector), equal for unit vectors and exactly
  0 when ``s == t``.
- Cross-frame relations: ``R`` reference-view patches ``r`` and ``S`` patches ``s`` of each other
  student view are sampled (``torch.Generator`` seeded from ``(seed, t)``); for each ``r`` the
  ``topk`` teacher-only tokens ``e`` most cosine-similar to the teacher's ``r`` (teacher tokens,
  fixed). *Angle* loss: for every triangle ``(r, s, e)`` the cosines of its angles at ``r``, ``e``
  and ``s`` are computed from the student's ``r, s`` and from the teacher's (``e`` is the
  teacher's in both); L1 between them, mean over triangles, summed over the three angles.
  *Distance* loss (KL mode of the trainer): the difference vectors ``r - s`` (the first
  ``min(R, S)`` patches paired), ``r - e`` and ``s - e``; per vector ``KL(softmax(d_t / T) ||
  softmax(d_s / T))`` over channels, Smooth-L1 (``beta``) of each KL value, mean per kind,
  summed over the three kinds. Both need a second student view and a teacher-only view; otherwise
  they are absent that iteration.
- Total ``huber + cosine + angle_weight * angle + distance_weight * distance`` is the single
  gradient (no Gradient Disentanglement, no DWA in the preset); the checkpoint metric is the total.

Harness: the objective makes its own student forward (it needs the tokens) and records its views
in the history (``views``, ``target_view``); the loop's own forward of its ANS batch is then
unused, which the ``free-geometry`` preset keeps to two views (``fan.max_views = 2``). Deviations:
the public trainer trains one LoRA per dataset over several scenes with batch 2 and layer-wise
tokens of DA3's backbone; here one scene, one sample per iteration, one token layer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from selfgeom.errors import BadInputError, ConfigError, ShapeError
from selfgeom.models.base import ModelInput, VFMAdapter, VFMOutput
from selfgeom.models.inputs import subset_inputs
from selfgeom.models.lora import set_train_mode
from selfgeom.tta.config import TTAConfig
from selfgeom.tta.objectives import Batch, LossTerms, TTAContext
from selfgeom.tta.peers.common import CONTRACT_COLUMNS, TERMS_COLUMN, WeightedSumObjective, frozen_model, peer_row
from selfgeom.tta.peers.free_geometry.config import FreeGeometryConfig

logger = logging.getLogger(__name__)

__all__ = [
    "FREE_GEOMETRY_TERMS",
    "FreeGeometry",
    "TokenSpec",
    "cross_frame_losses",
    "forward_with_tokens",
    "patch_token_losses",
    "sample_views",
    "token_spec",
]

FREE_GEOMETRY_TERMS: tuple[str, ...] = ("patch_huber", "patch_cos", "cf_angle", "cf_distance")


@dataclasses.dataclass(frozen=True)
class TokenSpec:
    """Where a model's multi-view tokens are: the output ``(1, N * T, D)`` of the named module,
    ``T`` tokens per view of which the first ``n_special`` are not patches."""

    module: str
    n_special: int


def token_spec(adapter: VFMAdapter) -> TokenSpec:
    """The token module of ``adapter``'s network (sg-tiny only, see the report for other models)."""
    if adapter.name == "sg-tiny":
        cfg = adapter.module.config
        return TokenSpec(module=f"global_blocks.{cfg.depth - 1}", n_special=1 + cfg.n_registers)
    raise ConfigError(
        f"Free-Geometry needs the intermediate tokens of {adapter.name!r}, which selfgeom does not expose yet; "
        "use sg-tiny, or add a token hook for this adapter (VGGT / DA3: the aggregator output)"
    )


@contextlib.contextmanager
def _tap(adapter: VFMAdapter, spec: TokenSpec) -> Iterator[list[torch.Tensor]]:
    store: list[torch.Tensor] = []
    modules = dict(adapter.module.named_modules())
    if spec.module not in modules:
        raise ConfigError(f"{adapter.name}: no module {spec.module!r} to read tokens from")
    handle = modules[spec.module].register_forward_hook(lambda _m, _i, out: store.append(out))
    try:
        yield store
    finally:
        handle.remove()


def forward_with_tokens(adapter: VFMAdapter, inputs: ModelInput, spec: TokenSpec) -> tuple[VFMOutput, torch.Tensor]:
    """The adapter's forward and its patch tokens ``(N, P, D)`` (in the graph when gradients are on)."""
    with _tap(adapter, spec) as store:
        out = adapter(inputs)
    if len(store) != 1:
        raise ConfigError(f"{adapter.name}: token module {spec.module!r} ran {len(store)} times in one forward")
    raw = store[0]
    n = inputs.n_views
    if raw.ndim != 3 or raw.shape[0] != 1 or raw.shape[1] % n:
        raise ShapeError(f"{adapter.name}: tokens of {spec.module!r} are {tuple(raw.shape)}, expected (1, {n} * T, D)")
    tokens = raw.reshape(n, raw.shape[1] // n, raw.shape[2])
    return out, tokens[:, spec.n_special :]


def sample_views(n_views: int, config: FreeGeometryConfig, seed: int, iteration: int) -> tuple[list[int], list[int]]:
    """The sample of ``iteration`` (teacher views, reference first) and the student's positions in it."""
    v = min(config.num_views, n_views)
    drawn = np.random.default_rng([seed, iteration]).permutation(n_views)[:v]
    teacher = [int(drawn[0]), *sorted(int(x) for x in drawn[1:])]
    k = max(1, min(v, math.floor((1.0 - config.mask_rate) * v + 0.5)))
    return teacher, [i * v // k for i in range(k)]


def _unit_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``1 - cos(a, b)`` over the last dim, as ``|n(a) - n(b)|^2 / 2`` (exactly 0 for ``a == b``)."""
    return 0.5 * (F.normalize(a, dim=-1) - F.normalize(b, dim=-1)).pow(2).sum(-1)


def patch_token_losses(
    student: torch.Tensor, teacher: torch.Tensor, *, delta: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth-L1 (``beta = delta``, mean over elements) and mean cosine distance of ``(V, P, D)`` tokens."""
    if student.shape != teacher.shape or student.ndim != 3:
        raise ShapeError(
            f"student and teacher tokens must be (V, P, D) alike, got {tuple(student.shape)}, {tuple(teacher.shape)}"
        )
    teacher = teacher.detach()
    return F.smooth_l1_loss(student, teacher, beta=delta), _unit_distance(student, teacher).mean()


def _cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (F.normalize(a, dim=-1, eps=1e-8) * F.normalize(b, dim=-1, eps=1e-8)).sum(-1)


def _kl(d_t: torch.Tensor, d_s: torch.Tensor, temperature: float) -> torch.Tensor:
    log_p = torch.log_softmax(d_t / temperature, dim=-1)
    log_q = torch.log_softmax(d_s / temperature, dim=-1)
    return (log_p.exp() * (log_p - log_q)).sum(-1)


def cross_frame_losses(
    student: torch.Tensor,
    teacher: torch.Tensor,
    extra: torch.Tensor,
    *,
    ref_idx: torch.Tensor,
    shared_idx: torch.Tensor,
    topk: int,
    temperature: float,
    huber_beta: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-frame angle and distance losses (module docstring).

    Args:
        student: ``(k, P, D)`` student tokens of the student views, view 0 the reference, ``k >= 2``.
        teacher: ``(k, P, D)`` teacher tokens of the same views.
        extra: ``(E, D)`` teacher tokens of the teacher-only views (all their patches), ``E >= 1``.
        ref_idx: ``(R,)`` reference patches; shared_idx: ``(S,)`` patches of the other views.
        topk: neighbours per reference patch (capped at ``E``).

    Returns:
        ``(angle, distance)`` 0-dim tensors.
    """
    if student.shape != teacher.shape or student.ndim != 3 or student.shape[0] < 2:
        raise ShapeError(
            f"cross_frame_losses needs (k >= 2, P, D) tokens alike, got {tuple(student.shape)}, {tuple(teacher.shape)}"
        )
    if extra.ndim != 2 or extra.shape[0] < 1 or extra.shape[1] != student.shape[2]:
        raise ShapeError(f"cross_frame_losses needs extra tokens (E >= 1, D), got {tuple(extra.shape)}")
    teacher, extra = teacher.detach(), extra.detach()
    r_t, r_s = teacher[0, ref_idx], student[0, ref_idx]  # (R, D)
    with torch.no_grad():
        sim = F.normalize(r_t, dim=-1) @ F.normalize(extra, dim=-1).T  # (R, E)
        e = extra[sim.topk(min(topk, extra.shape[0]), dim=-1).indices]  # (R, K, D)
    angle = r_s.new_zeros(())
    n_tri = 0
    for v in range(1, student.shape[0]):  # one shared view at a time bounds the (R, S, K, D) temporaries
        s_t, s_s = teacher[v, shared_idx], student[v, shared_idx]  # (S, D)
        rt, rs, ee = r_t[:, None, None], r_s[:, None, None], e[:, None]  # (R,1,1,D), (R,1,K,D)
        st, ss = s_t[None, :, None], s_s[None, :, None]  # (1,S,1,D)
        diffs = (
            (_cos(ss - rs, ee - rs), _cos(st - rt, ee - rt)),
            (_cos(rs - ee, ss - ee), _cos(rt - ee, st - ee)),
            (_cos(rs - ss, ee - ss), _cos(rt - st, ee - st)),
        )
        angle = angle + sum((a_s - a_t).abs().sum() for a_s, a_t in diffs)
        n_tri += diffs[0][0].numel()
    angle = angle / n_tri
    p = min(ref_idx.shape[0], shared_idx.shape[0])
    rp_t, rp_s, ep = r_t[:p], r_s[:p], e[:p]  # (p, D), (p, K, D)
    sp_t, sp_s = teacher[1:, shared_idx[:p]], student[1:, shared_idx[:p]]  # (k-1, p, D)

    def term(d_t: torch.Tensor, d_s: torch.Tensor) -> torch.Tensor:
        kl = _kl(d_t, d_s, temperature)
        return F.smooth_l1_loss(kl, torch.zeros_like(kl), beta=huber_beta)

    distance = (
        term(rp_t[None] - sp_t, rp_s[None] - sp_s)
        + term(rp_t[:, None] - ep, rp_s[:, None] - ep)
        + term(sp_t[:, :, None] - ep[None], sp_s[:, :, None] - ep[None])
    )
    return angle, distance


class FreeGeometry(WeightedSumObjective):
    """The Free-Geometry objective (module docstring); ``settings`` are its hyper-parameters."""

    name = "free-geometry"

    def __init__(self, config: TTAConfig, settings: FreeGeometryConfig) -> None:
        self.config = config
        self.settings = settings
        self._spec: TokenSpec | None = None

    def _weight(self, term: str) -> float:
        s = self.settings
        return {"patch_huber": s.huber_weight, "patch_cos": s.cosine_weight, "cf_angle": s.angle_weight,
                "cf_distance": s.distance_weight}[term]  # fmt: skip

    def loss_names(self) -> tuple[str, ...]:
        return tuple(k for k in FREE_GEOMETRY_TERMS if self._weight(k) > 0)

    def history_columns(self) -> tuple[str, ...]:
        return (*CONTRACT_COLUMNS, TERMS_COLUMN)

    def lora_target_regex(self, adapter: VFMAdapter) -> str:
        """QKV and the attention output projection of the adapter's QKV blocks."""
        qkv = adapter.qkv_target_regex
        if not qkv.endswith(r"\.qkv$"):
            raise ConfigError(f"{adapter.name}: cannot derive Free-Geometry's QKV+proj targets from {qkv!r}")
        return qkv[: -len(r"\.qkv$")] + r"\.(qkv|proj)$"

    def setup(self, ctx: TTAContext) -> None:
        self._spec = token_spec(ctx.adapter)
        if ctx.inputs.n_views < 2:
            raise BadInputError(
                f"Free-Geometry needs at least 2 views, scene has {ctx.inputs.n_views}", scene=ctx.scene.scene
            )

    def _student(self, ctx: TTAContext, inputs: ModelInput) -> tuple[VFMOutput, torch.Tensor]:
        assert self._spec is not None
        module = ctx.adapter.module
        set_train_mode(module)
        try:
            return forward_with_tokens(ctx.adapter, inputs, self._spec)
        finally:
            module.eval()

    def losses(self, ctx: TTAContext, batch: Batch, out: VFMOutput) -> LossTerms:
        """The terms of iteration ``batch.iteration``'s own sample (``batch`` views and ``out`` unused)."""
        if self._spec is None:
            raise ConfigError("FreeGeometry.losses called before setup")
        s, t, seed = self.settings, batch.iteration, self.config.seed
        teacher_views, pos = sample_views(ctx.inputs.n_views, s, seed, t)
        student_views = [teacher_views[p] for p in pos]
        terms: dict[str, Any] = {"teacher_views": teacher_views}
        with frozen_model(ctx.adapter.module):
            _, tok_t = forward_with_tokens(ctx.adapter, subset_inputs(ctx.inputs, teacher_views), self._spec)
        try:
            _, tok_s = self._student(ctx, subset_inputs(ctx.inputs, student_views))
        except BadInputError as exc:
            return LossTerms(values={}, logs=peer_row(student_views, terms, {}), n_matches=0,
                             skip=f"non-finite model output ({exc})")  # fmt: skip
        shared = tok_t[pos]
        values: dict[str, torch.Tensor] = {}
        huber, cos = patch_token_losses(tok_s, shared, delta=s.huber_delta)
        values["patch_huber"], values["patch_cos"] = huber, cos
        extra_pos = [i for i in range(len(teacher_views)) if i not in pos]
        if len(pos) >= 2 and extra_pos and (s.angle_weight > 0 or s.distance_weight > 0):
            n_patch = tok_s.shape[1]
            gen = torch.Generator().manual_seed(int(np.random.default_rng([seed, t, 1]).integers(2**62)))
            ref_idx = torch.randperm(n_patch, generator=gen)[: s.num_ref_samples].to(tok_s.device)
            shared_idx = torch.randperm(n_patch, generator=gen)[: s.num_shared_samples].to(tok_s.device)
            angle, distance = cross_frame_losses(
                tok_s, shared, tok_t[extra_pos].reshape(-1, tok_t.shape[-1]), ref_idx=ref_idx, shared_idx=shared_idx,
                topk=s.topk, temperature=s.distance_temperature, huber_beta=s.distance_huber_beta,
            )  # fmt: skip
            values["cf_angle"], values["cf_distance"] = angle, distance
        values = {k: v for k, v in values.items() if self._weight(k) > 0}
        terms.update({k: float(v.detach()) for k, v in values.items()})
        return LossTerms(values=values, logs=peer_row(student_views, terms, {}), n_matches=0)
