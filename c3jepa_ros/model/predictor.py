"""Control-conditioned JEPA predictor over OCPD states (paper Sec. III-D, Table I).

Inference API (used by evaluation and the MPC planner)::

    pred = predictor.rollout(hist_states,   # [B, H, 5, 128] observed OCPD states, oldest first
                             hist_ctrl,     # [B, H, 18]     control in force at each history state
                             future_ctrl)   # [B, N, F, 18]  N candidate command sequences
    # pred: [B, N, F, 5, 128], pred[:, n, j] = predicted state j+1 steps after the last history state

Control timing. ``c_t`` (CONVENTIONS.md: zero-order hold of the commands at the stamp of
state t) is the command acting over [t, t+1), so the transition z_t -> z_{t+1} is driven by
c_{<=t}. In a rollout ``future_ctrl[:, n, j]`` is the command applied at frame H-1+j (the
plan's first command acts from the last observed state on); it therefore replaces
``hist_ctrl[:, H-1]``, which is validated but does not enter the prediction. A recorded
window ``states[0:H+F]``, ``ctrl[0:H+F]`` is replayed with ``future_ctrl = ctrl[H-1:H+F-1]``.

Model. Tokens of each frame (5 per state, rows target, gripper, ctx3..5) get a learned
token-type and time embedding; a pre-norm transformer (GELU) attends frame-causally (tokens
of frame t see frames <= t, all tokens of their own frame included); an MLP embeds the
18-dim control of each frame into AdaLN-Zero shift/scale/gate for the tokens of that frame
(zero-initialised as in DiT, so every block starts as the identity). The head predicts the
change of each token in a normalised token space, so the untrained model is persistence.
Rollouts are autoregressive on the model's own predictions with a key/value cache: each
step computes only the new frame's 5 tokens. On an AVX-512 or AVX2 CPU the cached decode
runs on fused kernels (``model/decode_kernels.py``; the same results within fp32 rounding).
Rollouts longer than the trained window are re-anchored on the last H states (documented in
docs/PREDICTOR.md).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from c3jepa_ros.model import decode_kernels

log = logging.getLogger(__name__)


@dataclass
class PredictorConfig:
    """Architecture of the predictor; stored in the checkpoint's meta."""

    token_dim: int = 128
    n_tokens: int = 5
    ctrl_dim: int = 18
    width: int = 128
    depth: int = 6
    heads: int = 8
    mlp_ratio: float = 1.25
    dropout: float = 0.0  # on attention and MLP outputs, training only (no parameters)
    ctrl_hidden: int = 128
    history: int = 4
    future: int = 12
    # Standardise each control channel by train-set statistics before the control MLP. The
    # thruster commands vary ~8x less than the gripper's (std 0.08-0.14 against 0.25-0.86),
    # and without it the trained predictors left the thrusters unused (PREDICTOR.md).
    normalize_controls: bool = False

    @property
    def max_frames(self) -> int:
        return self.history + self.future

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PredictorConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown predictor config keys: {sorted(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def validate_controls(ctrl: Tensor, name: str) -> tuple[Tensor, int]:
    """Reject non-finite controls; clip to [-1, 1] and return (clipped, number clipped)."""
    if not torch.is_floating_point(ctrl):
        raise TypeError(f"{name}: controls must be floating point, got {ctrl.dtype}")
    finite = torch.isfinite(ctrl)
    if not bool(finite.all()):
        bad = (~finite).nonzero()[0].tolist()
        raise ValueError(f"{name}: {int((~finite).sum())} non-finite control values (first at index {bad})")
    outside = int((ctrl.abs() > 1.0).sum())
    return ctrl.clamp(-1.0, 1.0), outside


def _check_finite(x: Tensor, name: str) -> None:
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: {int((~torch.isfinite(x)).sum())} non-finite values")


class AdaLNBlock(nn.Module):
    """Pre-norm transformer block with AdaLN-Zero conditioning (DiT) and an optional KV cache."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, dropout: float = 0.0) -> None:
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(round(width * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width), nn.Dropout(dropout))
        self.drop = nn.Dropout(dropout)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        # AdaLN-Zero: shift, scale and gate start at zero, so the block starts as the identity.
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)
        one = torch.zeros(6, width)
        one[[1, 4]] = 1.0  # scale chunks enter as (1 + scale)
        self.register_buffer("_one", one.flatten(), persistent=False)

    def modulation(self, cond: Tensor) -> Tensor:
        """Per-frame condition [B, T, W] -> [B, T, 6W]: shift, 1 + scale, gate (x2)."""
        return self.ada(cond) + self._one

    def forward(self, x: Tensor, mod: Tensor, mask: Tensor | None = None,
                return_kv: bool = False) -> Tensor | tuple[Tensor, Tensor, Tensor]:
        """x [B, T*K, W] (K tokens per frame), mod = self.modulation(frame condition) [B, T, 6W].

        The modulation is per frame (computed once for the frame's K tokens). With ``return_kv``
        the keys and values are returned too, (x, k, v) with k, v [B, h, T*K, dh], for the
        rollouts' caches (differentiable)."""
        B, L, W = x.shape
        T = mod.shape[1]
        sh1, sc1, g1, sh2, sc2, g2 = mod[:, :, None].chunk(6, dim=-1)  # 6 x [B, T, 1, W]
        h = torch.addcmul(sh1, self.norm1(x).view(B, T, -1, W), sc1).view(B, L, W)
        qkv = self.qkv(h).view(B, L, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)  # [3, B, h, L, dh]
        a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)  # [B, h, L, dh]
        a = self.drop(self.proj(a.transpose(1, 2).reshape(B, L, W))).view(B, T, -1, W)  # [B, T, K, W]
        x = torch.addcmul(x.view(B, T, -1, W), g1, a)  # [B, T, K, W]
        h = torch.addcmul(sh2, self.norm2(x), sc2).view(B, L, W)
        out = torch.addcmul(x, g2, self.mlp(h).view(B, T, -1, W)).view(B, L, W)
        return (out, qkv[1], qkv[2]) if return_kv else out

    def decode_step(self, x: Tensor, mod: Tensor, k_prev: Tensor, v_prev: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Differentiable rollout step (training): the new frame's tokens x [B, K, W] with their
        modulation mod [B, 1, 6W] attend to the earlier frames' keys/values k_prev, v_prev
        [B, h, L, dh] and to themselves -> (x' [B, K, W], k, v [B, h, L+K, dh]). No in-place
        cache writes, so autograd can follow every step; ``decode`` is the inference twin."""
        B, K, W = x.shape
        sh1, sc1, g1, sh2, sc2, g2 = mod.chunk(6, dim=-1)  # 6 x [B, 1, W]
        h = torch.addcmul(sh1, self.norm1(x), sc1)
        q, k, v = self.qkv(h).view(B, K, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)  # 3 x [B, h, K, dh]
        k, v = torch.cat([k_prev, k], dim=2), torch.cat([v_prev, v], dim=2)  # [B, h, L+K, dh]
        a = F.scaled_dot_product_attention(q, k, v)  # the new frame sees every earlier frame and itself
        x = torch.addcmul(x, g1, self.drop(self.proj(a.transpose(1, 2).reshape(B, K, W))))
        h = torch.addcmul(sh2, self.norm2(x), sc2)
        return torch.addcmul(x, g2, self.mlp(h)), k, v

    def decode(self, x: Tensor, mod: Tensor, k_t: Tensor, v: Tensor, pos: int, stable: bool = False) -> Tensor:
        """One rollout step for the new frame of every candidate (inference only).

        x [M, K, W] new tokens of M rollouts, mod [M, 1, 6W] their frame's modulation. The cache
        holds each rollout's keys, transposed, k_t [M*h, dh, L], and values v [M*h, L, dh]
        (history prefix first, then its own frames); this frame's are written at pos..pos+K and
        the frame attends to 0..pos+K (everything earlier and itself: frame-causal).

        Keys are cached transposed so the score GEMM reads them with unit stride (about 2x
        faster than a transposed view at these sizes). Without ``stable`` the softmax skips the
        max subtraction (two fewer passes over the scores) and normalises after the value
        GEMM, on [K, dh] instead of [K, L]; a score past exp's fp32 range turns the output into
        inf/NaN, which ``ControlPredictor._decode_window`` detects and answers by rerunning the
        window with ``stable``. ``decode_fused`` is the same step with the fused CPU kernels."""
        M, K, W = x.shape
        nh, dh = self.heads, W // self.heads
        end = pos + K
        # functional calls, not module calls: this runs depth x steps times per rollout and the
        # module __call__ machinery is a measurable share of it at MPC batch sizes
        sh1, sc1, g1, sh2, sc2, g2 = mod.chunk(6, dim=-1)  # 6 x [M, 1, W]
        h = torch.addcmul(sh1, F.layer_norm(x, (W,), eps=self.norm1.eps), sc1)  # [M, K, W]
        q, k, val = F.linear(h, self.qkv.weight, self.qkv.bias).view(M, K, 3, nh, dh).unbind(2)  # 3 x [M, K, h, dh]
        k_t.view(M, nh, dh, -1)[..., pos:end] = k.permute(0, 2, 3, 1)  # [M, h, dh, K]
        v.view(M, nh, -1, dh)[:, :, pos:end] = val.transpose(1, 2)  # [M, h, K, dh]
        q = q.transpose(1, 2).reshape(M * nh, K, dh).mul_(dh ** -0.5)  # [M*h, K, dh], a copy
        s = torch.bmm(q, k_t[:, :, :end])  # [M*h, K, end]
        if stable:
            s = s - s.amax(dim=-1, keepdim=True)
        e = s.exp_()  # unnormalised attention weights
        a = torch.bmm(e, v[:, :end]).div_(e.sum(dim=-1, keepdim=True))  # [M*h, K, dh]
        a = F.linear(a.view(M, nh, K, dh).transpose(1, 2).reshape(M, K, W), self.proj.weight, self.proj.bias)
        x = torch.addcmul(x, g1, a)  # [M, K, W]
        h = torch.addcmul(sh2, F.layer_norm(x, (W,), eps=self.norm2.eps), sc2)
        fc1, fc2 = self.mlp[0], self.mlp[2]
        h = F.linear(F.gelu(F.linear(h, fc1.weight, fc1.bias)), fc2.weight, fc2.bias)
        return torch.addcmul(x, g2, h)  # [M, K, W]

    def decode_fused(self, x: Tensor, pending: tuple[Tensor, ...] | None, mod: Tensor,
                     prefix: tuple[Tensor, Tensor], cache: tuple[Tensor, Tensor], pos: int,
                     ops) -> tuple[Tensor, tuple[Tensor, ...]]:
        """``decode`` on the fused CPU kernels (``ops`` = ``decode_kernels.fused_ops(...)``).

        Same result as ``decode``, with the keys and values split in two: ``prefix`` holds the
        history prefix once per history (k [B*h, dh, P] transposed, v [B*h, P, dh]), ``cache``
        the candidate's own frames (k_t [M*h, dh, L], v [M*h, L, dh]), this frame written at
        pos..pos+K. Each residual, and the bias of the layer that feeds it, is folded into the
        layer norm that follows: the block's last residual comes back unapplied as ``pending`` =
        (MLP output before its bias [M, K, W], that bias [W], gate [M, 1, W]) for the next
        block's (or the head's) norm; ``pending`` in is the previous block's (None for the
        first). The qkv bias is added inside the attention kernel, which uses the
        max-subtracted softmax (no ``stable`` rerun). The dense layers run without bias, so no
        output is first filled with it."""
        M, K, W = x.shape
        sh1, sc1, g1, sh2, sc2, g2 = mod.chunk(6, dim=-1)  # 6 x [M, 1, W]
        if pending is None:
            h = ops.adaln(x, sh1, sc1, 0.0, self.norm1.eps)  # [M, K, W]
        else:
            x, h = ops.adaln_residual(x, *pending, sh1, sc1, 0.0, self.norm1.eps)
        qkv = F.linear(h, self.qkv.weight).view(M, K, 3, self.heads, W // self.heads)  # bias added by the kernel
        a = F.linear(ops.decode_attention(qkv, self.qkv.bias, *prefix, *cache, pos), self.proj.weight)  # [M, K, W]
        x, h = ops.adaln_residual(x, a, self.proj.bias, g1, sh2, sc2, 0.0, self.norm2.eps)
        fc1, fc2 = self.mlp[0], self.mlp[2]
        h = ops.bias_gelu(F.linear(h, fc1.weight), fc1.bias)  # [M, K, hidden]
        return x, (F.linear(h, fc2.weight), fc2.bias, g2)


class FinalLayer(nn.Module):
    """AdaLN-modulated norm and a zero-initialised projection back to token space (DiT)."""

    def __init__(self, width: int, token_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.out = nn.Linear(width, token_dim)
        for lin in (self.ada[1], self.out):  # zero output at init: the model starts as persistence
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x [B, T*K, W], cond [B, T, W] (per frame) -> [B, T*K, D]."""
        B, L, W = x.shape
        T = cond.shape[1]
        return self.modulated(x.view(B, T, -1, W), self.ada(cond)[:, :, None]).view(B, L, -1)

    def modulated(self, x: Tensor, mod: Tensor) -> Tensor:
        """x [..., K, W], mod = ada(cond) [..., 1, 2W] (shift, scale) -> [..., K, D]."""
        shift, scale = mod.chunk(2, dim=-1)
        return self.out(torch.addcmul(shift, self.norm(x), 1 + scale))

    def modulated_fused(self, x: Tensor, pending: tuple[Tensor, ...], mod: Tensor, ops) -> Tensor:
        """``modulated`` after the last block's unapplied residual ``pending`` (``decode_fused``)."""
        shift, scale = mod.chunk(2, dim=-1)
        return self.out(ops.adaln_residual(x, *pending, shift, scale, 1.0, self.norm.eps)[1])


class ControlPredictor(nn.Module):
    """OCPD state predictor conditioned on the 18-dim thruster + gripper command."""

    def __init__(self, config: PredictorConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or PredictorConfig()
        self.in_proj = nn.Linear(c.token_dim, c.width)
        self.type_emb = nn.Parameter(torch.randn(c.n_tokens, c.width) * 0.02)  # [K, W]
        self.time_emb = nn.Parameter(torch.randn(c.max_frames, c.width) * 0.02)  # [T, W]
        self.mask_token = nn.Parameter(torch.randn(c.token_dim) * 0.02)  # normalised token space
        self.ctrl_mlp = nn.Sequential(nn.Linear(c.ctrl_dim, c.ctrl_hidden), nn.SiLU(),
                                      nn.Linear(c.ctrl_hidden, c.width))
        self.blocks = nn.ModuleList(AdaLNBlock(c.width, c.heads, c.mlp_ratio, c.dropout) for _ in range(c.depth))
        self.final = FinalLayer(c.width, c.token_dim)
        # Token normalisation (per-slot mean, per-slot scalar scale keeps cosine geometry); set
        # from training data by the trainer and saved with the weights.
        self.register_buffer("token_mean", torch.zeros(c.n_tokens, c.token_dim))  # [K, D]
        self.register_buffer("token_scale", torch.ones(c.n_tokens, 1))  # [K, 1]
        if c.normalize_controls:
            self.register_buffer("ctrl_mean", torch.zeros(c.ctrl_dim))  # [C]
            self.register_buffer("ctrl_scale", torch.ones(c.ctrl_dim))  # [C]
        self._masks: dict[tuple[int, str], Tensor] = {}  # frame-causal masks by (frames, device)
        self.last_clipped = 0  # control values clipped by the last call (reported, not silent)
        self.model_id, self.encoder_model_id = "untrained", ""  # set by save/load_predictor

    @property
    def history(self) -> int:
        return self.config.history

    @property
    def future(self) -> int:
        return self.config.future

    # -- helpers -------------------------------------------------------------------------
    def normalize(self, states: Tensor) -> Tensor:
        return (states - self.token_mean) / self.token_scale  # [..., K, D]

    def denormalize(self, states: Tensor) -> Tensor:
        return states * self.token_scale + self.token_mean  # [..., K, D]

    def set_normalization(self, mean: Tensor, scale: Tensor) -> None:
        self.token_mean.copy_(mean.reshape_as(self.token_mean))
        self.token_scale.copy_(scale.reshape_as(self.token_scale).clamp_min(1e-6))

    def set_control_normalization(self, mean: Tensor, scale: Tensor) -> None:
        if not self.config.normalize_controls:
            raise ValueError("set_control_normalization needs a predictor built with normalize_controls")
        self.ctrl_mean.copy_(mean.reshape_as(self.ctrl_mean))
        self.ctrl_scale.copy_(scale.reshape_as(self.ctrl_scale).clamp_min(1e-3))

    def control_condition(self, ctrl: Tensor) -> Tensor:
        """Controls [..., C] in command units (already clipped to [-1, 1]) -> conditioning [..., W]."""
        if self.config.normalize_controls:
            ctrl = (ctrl - self.ctrl_mean) / self.ctrl_scale  # [..., C]
        return self.ctrl_mlp(ctrl)  # [..., W]

    def _embed(self, x_norm: Tensor, ctrl: Tensor, t0: int) -> tuple[Tensor, Tensor]:
        """x_norm [B, T, K, D], ctrl [B, T, C] for frames t0..t0+T -> tokens [B, T*K, W], cond [B, T, W]."""
        B, T, K, _ = x_norm.shape
        if t0 + T > self.config.max_frames:
            raise ValueError(f"frames {t0}..{t0 + T} exceed the model's {self.config.max_frames}-frame window")
        x = self.in_proj(x_norm) + self.type_emb + self.time_emb[t0:t0 + T, None]  # [B, T, K, W]
        return x.reshape(B, T * K, -1), self.control_condition(ctrl)  # [B, T*K, W], [B, T, W]

    def modulations(self, cond: Tensor) -> tuple[tuple[Tensor, ...], Tensor]:
        """Frame conditions [..., W] -> every block's modulation (depth x [..., 6W]) and the head's
        ([..., 2W]) from one GEMM: the same numbers as each block's ``modulation``, but one
        matrix product instead of depth + 1 small ones (the batch-1 forward is op-bound)."""
        W = self.config.width
        weight = torch.cat([blk.ada[1].weight for blk in self.blocks] + [self.final.ada[1].weight])
        bias = torch.cat([blk.ada[1].bias + blk._one for blk in self.blocks] + [self.final.ada[1].bias])
        mods = F.linear(F.silu(cond), weight, bias)  # [..., depth*6W + 2W]
        return mods[..., :-2 * W].chunk(len(self.blocks), dim=-1), mods[..., -2 * W:]

    def frame_causal_mask(self, frames: int, device: torch.device) -> Tensor:
        """[frames*K, frames*K] bool, True = attend: each token sees its own and earlier frames."""
        key = (frames, str(device))
        mask = self._masks.get(key)
        if mask is None:
            frame = torch.arange(frames, device=device).repeat_interleave(self.config.n_tokens)
            mask = self._masks[key] = frame[:, None] >= frame[None, :]
        return mask

    def _check_inputs(self, states: Tensor, ctrl: Tensor, name: str) -> None:
        c = self.config
        if states.shape[-2:] != (c.n_tokens, c.token_dim):
            raise ValueError(f"{name}: states must end in [{c.n_tokens}, {c.token_dim}], got {tuple(states.shape)}")
        if ctrl.shape[-1] != c.ctrl_dim:
            raise ValueError(f"{name}: controls must end in [{c.ctrl_dim}], got {tuple(ctrl.shape)}")
        _check_finite(states, f"{name} states")

    # -- training forward ----------------------------------------------------------------
    def forward(self, states: Tensor, ctrl: Tensor, masked: Tensor | None = None) -> Tensor:
        """Teacher-forced next-state prediction.

        states [B, T, K, D], ctrl [B, T, C], masked bool [B, T, K] (input tokens replaced by the
        learned mask token) -> pred [B, T, K, D], pred[:, t] predicts states[:, t+1].
        """
        self._check_inputs(states, ctrl, "forward")
        ctrl, self.last_clipped = validate_controls(ctrl, "forward ctrl")
        B, T, K, _ = states.shape
        x_norm = self.normalize(states)  # [B, T, K, D]
        if masked is not None:
            x_norm = torch.where(masked[..., None], self.mask_token.to(x_norm.dtype), x_norm)
        x, cond = self._embed(x_norm, ctrl, 0)  # [B, T*K, W]
        mask = self.frame_causal_mask(T, states.device)  # [T*K, T*K]
        block_mods, head_mod = self.modulations(cond)  # depth x [B, T, 6W], [B, T, 2W]
        for blk, mod in zip(self.blocks, block_mods):
            x = blk(x, mod, mask)
        delta = self.final.modulated(x.view(B, T, K, -1), head_mod[:, :, None])  # [B, T, K, D]
        return self.denormalize(x_norm + delta)

    # -- inference -----------------------------------------------------------------------
    @torch.inference_mode()
    def rollout(self, hist_states: Tensor, hist_ctrl: Tensor, future_ctrl: Tensor,
                use_cache: bool = True) -> Tensor:
        """Free autoregressive rollout of N candidate command sequences (see module doc).

        hist_states [B, H, K, D], hist_ctrl [B, H, C], future_ctrl [B, N, F, C] -> [B, N, F, K, D]
        """
        self._check_inputs(hist_states, hist_ctrl, "rollout hist")
        B, H = hist_states.shape[:2]
        if hist_ctrl.shape[:2] != (B, H):
            raise ValueError(f"hist_ctrl {tuple(hist_ctrl.shape)} does not match hist_states {tuple(hist_states.shape)}")
        if future_ctrl.dim() != 4 or future_ctrl.shape[0] != B or future_ctrl.shape[-1] != self.config.ctrl_dim:
            raise ValueError(f"future_ctrl must be [B={B}, N, F, {self.config.ctrl_dim}], got {tuple(future_ctrl.shape)}")
        if not 1 <= H <= self.config.history:
            raise ValueError(f"history length {H} must be in 1..{self.config.history} (the trained history)")
        hist_ctrl, n1 = validate_controls(hist_ctrl, "rollout hist_ctrl")
        future_ctrl, n2 = validate_controls(future_ctrl, "rollout future_ctrl")
        if n1 + n2:
            log.warning("predictor rollout clipped %d control values to [-1, 1]", n1 + n2)
        _, N, Fh, C = future_ctrl.shape
        K, D = hist_states.shape[-2:]
        step = self.config.future  # steps that fit the trained window
        pieces = []
        states, prefix, rem = hist_states, hist_ctrl[:, :H - 1], future_ctrl  # rem [b, n, F_rem, C]
        while True:
            k = min(step, rem.shape[2])
            pred = self._rollout_window(states, prefix, rem[:, :, :k], use_cache)  # [b, n, k, K, D]
            pieces.append(pred.reshape(B, N, k, K, D))
            if rem.shape[2] == k:
                break
            # Re-anchor on the last H frames of each candidate's own trajectory.
            b, n = rem.shape[:2]
            seq_s = torch.cat([states.repeat_interleave(n, 0), pred.flatten(0, 1)], 1)  # [b*n, H+k, K, D]
            seq_c = torch.cat([prefix.repeat_interleave(n, 0), rem[:, :, :k].flatten(0, 1)], 1)  # [b*n, H-1+k, C]
            states, prefix = seq_s[:, -H:], seq_c[:, seq_c.shape[1] - (H - 1):]
            rem = rem[:, :, k:].reshape(b * n, 1, -1, C)
        self.last_clipped = n1 + n2
        return torch.cat(pieces, dim=2)

    def rollout_differentiable(self, hist: Tensor, prefix_ctrl: Tensor, fut: Tensor) -> Tensor:
        """Free rollout with gradients, for training on the model's own predictions.

        hist [B, H, K, D], prefix_ctrl [B, H-1, C] (controls of frames 0..H-2), fut [B, F, C]
        (controls of frames H-1..H+F-2; H <= history, F <= future) -> [B, F, K, D]. Same result as
        ``rollout`` with one candidate, but each step's keys/values are concatenated rather
        than written into a preallocated cache, so autograd can follow them; each step costs
        only the new frame's tokens, unlike the no-cache window."""
        B, H, K, D = hist.shape
        c = self.config
        if fut.shape[1] > c.future or not 1 <= H <= c.history:
            raise ValueError(f"{H} history + {fut.shape[1]} future frames exceed the trained {c.history} + {c.future}")
        off = c.history - H
        prefix_ctrl, fut = prefix_ctrl.clamp(-1.0, 1.0), fut.clamp(-1.0, 1.0)  # as forward() and rollout()
        hist_norm = self.normalize(hist)  # [B, H, K, D]
        empty = hist.new_zeros(B, c.heads, 0, c.width // c.heads)
        caches = self._history_prefix(hist_norm, prefix_ctrl, off) or [(empty, empty) for _ in self.blocks]
        cond_f = self.control_condition(fut)  # [B, F, W]
        cur, preds = hist_norm[:, -1], []  # normalised state of frame H-1+j, [B, K, D]
        for j in range(fut.shape[1]):
            x = self.in_proj(cur) + self.type_emb + self.time_emb[off + H - 1 + j]  # [B, K, W]
            cj = cond_f[:, j:j + 1]  # [B, 1, W]
            for i, blk in enumerate(self.blocks):
                x, k, v = blk.decode_step(x, blk.modulation(cj), *caches[i])
                caches[i] = (k, v)
            cur = cur + self.final(x, cj).view(B, K, D)
            preds.append(cur)
        return self.denormalize(torch.stack(preds, 1))  # [B, F, K, D]

    def _rollout_window(self, hist: Tensor, prefix_ctrl: Tensor, fut: Tensor, use_cache: bool) -> Tensor:
        """hist [B, H, K, D], prefix_ctrl [B, H-1, C] (controls of frames 0..H-2), fut [B, N, F, C]
        (control of frames H-1..H+F-2) with H+F <= max_frames -> [B, N, F, K, D]."""
        B, H, K, D = hist.shape
        N, Fh = fut.shape[1:3]
        M = B * N
        off = self.config.history - H  # a shorter history keeps the anchor at its trained position
        hist_norm = self.normalize(hist)  # [B, H, K, D]
        preds = []
        if not use_cache:
            seq = hist_norm.repeat_interleave(N, 0)  # [M, H, K, D]
            ctrl = prefix_ctrl.repeat_interleave(N, 0)  # [M, H-1, C]
            for j in range(Fh):
                c = torch.cat([ctrl, fut.flatten(0, 1)[:, :j + 1]], dim=1)  # [M, H+j, C]
                x, cond = self._embed(seq, c, off)
                mask = self.frame_causal_mask(seq.shape[1], seq.device)
                for blk in self.blocks:
                    x = blk(x, blk.modulation(cond), mask)
                nxt = self.final(x[:, -K:], cond[:, -1:]).view(M, K, D) + seq[:, -1]  # [M, K, D]
                preds.append(nxt)
                seq = torch.cat([seq, nxt[:, None]], dim=1)
            return self.denormalize(torch.stack(preds, 1)).view(B, N, Fh, K, D)
        return self._decode_window(hist_norm, prefix_ctrl, fut, off, stable=False)

    def _decode_window(self, hist_norm: Tensor, prefix_ctrl: Tensor, fut: Tensor, off: int, stable: bool) -> Tensor:
        """KV-cached rollout of ``_rollout_window`` from normalised history [B, H, K, D] -> [B, N, F, K, D]."""
        B, H, K, D = hist_norm.shape
        N, Fh = fut.shape[1:3]
        M = B * N
        c = self.config
        nh, dh = c.heads, c.width // c.heads
        P = (H - 1) * K  # history prefix tokens, the same for every candidate
        # The plan's controls are known up front: one GEMM gives every block's (and the head's)
        # modulation for all steps.
        block_mods, head_mod = self.modulations(self.control_condition(fut).view(M, Fh, -1))  # depth x [M, F, 6W], [M, F, 2W]
        cur = hist_norm[:, -1, None].expand(B, N, K, D).reshape(M, K, D)  # normalised state of frame H-1+j
        ops = decode_kernels.fused_ops(cur, nh, K)  # None: plain PyTorch ops
        prefix = self._history_prefix(hist_norm, prefix_ctrl, off)  # depth x (k_p, v_p [B, h, P, dh]) or None
        if ops is None:  # caches of the history prefix (broadcast to every candidate) and the own frames
            L = P + Fh * K
            caches = [(hist_norm.new_empty(M * nh, dh, L), hist_norm.new_empty(M * nh, L, dh)) for _ in self.blocks]
            for (k_t, v), (k_p, v_p) in zip(caches, prefix or ()):
                k_t.view(B, N, nh, dh, L)[..., :P] = k_p.transpose(-1, -2)[:, None]
                v.view(B, N, nh, L, dh)[:, :, :, :P] = v_p[:, None]
        else:  # the kernel reads the prefix once per history: caches hold the own frames only
            caches = [(hist_norm.new_empty(M * nh, dh, Fh * K), hist_norm.new_empty(M * nh, Fh * K, dh))
                      for _ in self.blocks]
            empty = hist_norm.new_empty(B, nh, 0, dh)
            shared = [(k_p.transpose(-1, -2).reshape(B * nh, dh, P).contiguous(),  # [B*h, dh, P]
                       v_p.reshape(B * nh, P, dh).contiguous())  # [B*h, P, dh]
                      for k_p, v_p in (prefix or [(empty, empty)] * len(self.blocks))]
        preds = []
        for j in range(Fh):
            emb = self.type_emb + self.time_emb[off + H - 1 + j]  # [K, W]
            x = self.in_proj(cur) + emb  # [M, K, W]
            if ops is None:
                for blk, mod, (k_t, v) in zip(self.blocks, block_mods, caches):
                    x = blk.decode(x, mod[:, j:j + 1], k_t, v, P + j * K, stable)
                cur = cur + self.final.modulated(x, head_mod[:, j:j + 1])  # [M, K, D]
            else:
                pending = None
                for blk, mod, kv, kv_p in zip(self.blocks, block_mods, caches, shared):
                    x, pending = blk.decode_fused(x, pending, mod[:, j:j + 1], kv_p, kv, j * K, ops)
                cur = cur + self.final.modulated_fused(x, pending, head_mod[:, j:j + 1], ops)  # [M, K, D]
            preds.append(cur)
        out = torch.stack(preds, 1)  # [M, F, K, D]
        if ops is None and not stable and not bool(torch.isfinite(out).all()):
            log.debug("rollout scores left exp's range; rerunning with the max-subtracted softmax")
            return self._decode_window(hist_norm, prefix_ctrl, fut, off, stable=True)
        return self.denormalize(out).view(B, N, Fh, K, D)

    def _history_prefix(self, hist_norm: Tensor, prefix_ctrl: Tensor, off: int) -> list[tuple[Tensor, Tensor]] | None:
        """Keys and values of the history frames 0..H-2, once per history (not per candidate):
        depth x (k_p, v_p [B, h, (H-1)*K, dh]); None for a one-state history."""
        H = hist_norm.shape[1]
        if H == 1:
            return None
        x, cond = self._embed(hist_norm[:, :H - 1], prefix_ctrl, off)  # [B, P, W]
        mask = self.frame_causal_mask(H - 1, hist_norm.device)
        kv = []
        for blk in self.blocks:
            x, k_p, v_p = blk(x, blk.modulation(cond), mask, return_kv=True)
            kv.append((k_p, v_p))
        return kv


def predictor_loss(model: ControlPredictor, pred: Tensor, target: Tensor,
                   cos_weight: float = 1.0) -> tuple[Tensor, dict[str, float]]:
    """Token MSE + cosine distance in the model's normalised token space.

    pred, target [..., K, D] -> (scalar loss, {"mse", "cos"})."""
    p, t = model.normalize(pred), model.normalize(target)
    mse = (p - t).pow(2).mean()
    cos = (1 - F.cosine_similarity(p, t, dim=-1)).mean()
    loss = mse + cos_weight * cos
    return loss, {"mse": float(mse.detach()), "cos": float(cos.detach())}


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def save_predictor(model: ControlPredictor, path_stem, encoder_model_id: str, extra: dict | None = None) -> str:
    """Write ``<stem>.safetensors`` + ``<stem>.json`` (meta: config, encoder_model_id); returns the model id."""
    from c3jepa_ros.model.checkpoint import save_checkpoint

    if not encoder_model_id:
        raise ValueError("a predictor checkpoint needs the encoder_model_id of the tokens it was trained on")
    meta = {"kind": "predictor", "encoder_model_id": encoder_model_id, **(extra or {})}
    model_id = save_checkpoint(path_stem, model.state_dict(), model.config.to_dict(), meta)
    model.model_id, model.encoder_model_id = model_id, encoder_model_id
    return model_id


def load_predictor(path_stem, expected_encoder_id: str | None = None,
                   device: str | torch.device = "cpu") -> ControlPredictor:
    """Load a predictor checkpoint (no code executed); shapes are checked against the config.

    With ``expected_encoder_id`` a checkpoint trained on another encoder's tokens is refused
    (its latent space is a different one). The model gets ``model_id``, ``encoder_model_id``
    and ``meta`` attributes and is returned in eval mode."""
    from c3jepa_ros.model.checkpoint import CheckpointError, check_state_dict, load_checkpoint

    sd, meta = load_checkpoint(path_stem)
    if meta.get("kind", "predictor") != "predictor":
        raise CheckpointError(f"checkpoint {path_stem} is a {meta.get('kind')!r}, not a predictor")
    enc = meta.get("encoder_model_id", "")
    if not enc:
        raise CheckpointError(f"predictor checkpoint {path_stem} does not record its encoder_model_id")
    if expected_encoder_id is not None and enc != expected_encoder_id:
        raise CheckpointError(f"predictor checkpoint {path_stem} was trained on tokens of encoder {enc!r}, "
                              f"but the tokens given come from encoder {expected_encoder_id!r}; retrain or "
                              f"pick the matching checkpoint")
    try:
        config = PredictorConfig.from_dict(meta["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"predictor checkpoint {path_stem}: bad config: {exc}") from exc
    model = ControlPredictor(config)
    check_state_dict(model, sd)
    model.load_state_dict(sd)
    model.model_id, model.encoder_model_id, model.meta = meta["model_id"], enc, meta
    return model.to(device).eval()
