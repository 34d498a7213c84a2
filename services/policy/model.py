"""Torque-augmented ACT (tab:app_act_hyper): a CVAE over action chunks with a DETR-style transformer.

Only policy and training code import this module (it needs torch); robot and station hosts never do.

Reading of the paper's "torque is embedded and injected into both the ACT encoder and decoder"
(docs/policy.md has the full version):

* CVAE encoder input: ``[CLS, proprio, torque, a_1..a_k]`` (the torque token is the addition), so torque
  shapes the latent z.
* Transformer (generator) memory: ``[z, proprio, torque, image features...]``; the decoder's chunk queries
  cross-attend to it, so every decoder layer sees torque.

With ``use_torque=False`` neither token nor its projection exists: the parameter set, the token layout and
the outputs are those of plain ACT (tonyzhaozh/act ``detr_vae.py``), so the ablation is exact.

Parameter names follow the original ACT code (``encoder_action_proj``, ``input_proj_robot_state``,
``additional_pos_embed``, ...), and the backbone follows torchvision's ResNet-18 exactly, so torchvision's
published ImageNet weights load from a local file (:func:`load_backbone_weights`). Unlike the original, the
decoder output is that of its *last* layer after all configured layers ran (act#52: the original silently
used only the first of its 7 layers).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

log = logging.getLogger(__name__)

#: The action vector everywhere: base twist, then the arms in qpos order (INTERFACES.md).
ACTION_NAMES: tuple[str, ...] = (
    "base_vx_mps",
    "base_vy_mps",
    "base_wz_radps",
    *(f"left_joint{i}_rad" for i in range(1, 7)),
    "left_gripper_m",
    *(f"right_joint{i}_rad" for i in range(1, 7)),
    "right_gripper_m",
)
#: Proprioception: qpos (14) then the measured base twist (3).
PROPRIO_NAMES: tuple[str, ...] = (*ACTION_NAMES[3:], "base_vx_mps", "base_vy_mps", "base_wz_radps")
#: Torque: measured efforts in qpos order (gravity included, as the PiPER reports them).
TORQUE_NAMES: tuple[str, ...] = tuple(n.replace("_rad", "_nm").replace("_m", "_effort") for n in ACTION_NAMES[3:])
CAMERAS: tuple[str, ...] = ("head", "left_wrist", "right_wrist")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ActConfig:
    """The network's shape. Defaults are the paper's (tab:app_act_hyper); chunk 30-100 per checkpoint."""

    cameras: tuple[str, ...] = CAMERAS
    image_hw: tuple[int, int] = (224, 224)
    action_dim: int = len(ACTION_NAMES)
    proprio_dim: int = len(PROPRIO_NAMES)
    torque_dim: int = len(TORQUE_NAMES)
    use_torque: bool = True
    hidden_dim: int = 512
    n_heads: int = 8
    ff_dim: int = 3200
    enc_layers: int = 4
    dec_layers: int = 7
    vae_enc_layers: int = 4
    dropout: float = 0.1
    latent_dim: int = 32
    kl_weight: float = 10.0
    chunk: int = 50
    backbone_width: int = 64  # torchvision's ResNet-18 is 64; narrower only for reduced CPU configs

    def validate(self) -> None:
        problems = []
        if not 1 <= self.chunk <= 400:
            problems.append(f"chunk {self.chunk} outside 1..400 (the paper uses 30 to 100)")
        if self.hidden_dim % self.n_heads:
            problems.append(f"hidden_dim {self.hidden_dim} is not divisible by n_heads {self.n_heads}")
        if self.dec_layers < 1 or self.enc_layers < 1 or self.vae_enc_layers < 1:
            problems.append("every layer count must be at least 1")
        if not self.cameras:
            problems.append("at least one camera")
        if min(self.image_hw) < 32:
            problems.append(f"image_hw {self.image_hw} below 32 px (the backbone downsamples 32x)")
        if problems:
            raise ValueError("bad ACT config: " + "; ".join(problems))

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ActConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown ACT config keys {sorted(unknown)}")
        out = dict(data)
        for key in ("cameras", "image_hw"):
            if key in out:
                out[key] = tuple(out[key])
        return cls(**out)


#: A reduced configuration that keeps 10 Hz on a 2-core CPU (docs/policy.md has the measurements).
REDUCED = ActConfig(
    image_hw=(96, 128),
    hidden_dim=256,
    n_heads=8,
    ff_dim=1024,
    enc_layers=2,
    dec_layers=3,
    vae_enc_layers=2,
    chunk=50,
    backbone_width=32,
)
#: A tiny one for tests and quick smoke runs.
TINY = ActConfig(
    image_hw=(64, 64),
    hidden_dim=32,
    n_heads=4,
    ff_dim=64,
    enc_layers=1,
    dec_layers=2,
    vae_enc_layers=1,
    chunk=8,
    backbone_width=8,
)
PRESETS: dict[str, ActConfig] = {"paper": ActConfig(), "reduced": REDUCED, "tiny": TINY}


# --------------------------------------------------------------------------- ResNet-18 (torchvision names)


class BasicBlock(nn.Module):
    """torchvision.models.resnet.BasicBlock, same parameter names."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        result: Tensor = self.relu(out + identity)
        return result


class ResNet18(nn.Module):
    """torchvision's ResNet-18 trunk up to layer4 (no avgpool/fc: ACT uses the feature map).

    Batch norm is frozen as in ACT/DETR (statistics and affine parameters fixed), which is what makes
    ImageNet weights useful with small batches. ``width`` 64 is torchvision's; smaller is for reduced configs.
    """

    def __init__(self, width: int = 64) -> None:
        super().__init__()
        w = width
        self.out_channels = 8 * w
        self.conv1 = nn.Conv2d(3, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(w, w), BasicBlock(w, w))
        self.layer2 = nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w))
        self.layer3 = nn.Sequential(BasicBlock(2 * w, 4 * w, 2), BasicBlock(4 * w, 4 * w))
        self.layer4 = nn.Sequential(BasicBlock(4 * w, 8 * w, 2), BasicBlock(8 * w, 8 * w))
        for mod in self.modules():
            if isinstance(mod, nn.Conv2d):
                nn.init.kaiming_normal_(mod.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(mod, nn.BatchNorm2d):
                mod.weight.requires_grad_(False)
                mod.bias.requires_grad_(False)

    def train(self, mode: bool = True) -> ResNet18:
        super().train(mode)
        for mod in self.modules():  # frozen batch norm: always use the running statistics
            if isinstance(mod, nn.BatchNorm2d):
                mod.eval()
        return self

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out: Tensor = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return out


def load_backbone_weights(backbone: ResNet18, path: str | Path) -> None:
    """Load torchvision's ResNet-18 weights from a local file, strictly (every key, every shape).

    ``.safetensors`` is read directly. A ``.pth`` as torchvision publishes it is read with
    ``torch.load(weights_only=True)``, torch's restricted loader that only rebuilds tensors and never runs
    code from the file. The classifier (``fc.*``) is dropped: ACT uses the layer4 feature map.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights {path} not found (nothing is downloaded at run time)")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(state).__name__}")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    result = backbone.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{path} is not a torchvision ResNet-18 state dict of this width: missing {result.missing_keys[:5]}, "
            f"unexpected {result.unexpected_keys[:5]}"
        )
    log.info("backbone: loaded %d tensors from %s", len(state), path)


# --------------------------------------------------------------------------- transformer (DETR, post-norm)


def _with_pos(x: Tensor, pos: Tensor | None) -> Tensor:
    return x if pos is None else x + pos


class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.linear1 = nn.Linear(d, ff)
        self.linear2 = nn.Linear(ff, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, src: Tensor, pos: Tensor | None, pad_mask: Tensor | None = None) -> Tensor:
        q = k = _with_pos(src, pos)
        src = self.norm1(src + self.dropout1(self.self_attn(q, k, src, key_padding_mask=pad_mask)[0]))
        ff = self.linear2(self.dropout(torch.relu(self.linear1(src))))
        out: Tensor = self.norm2(src + self.dropout2(ff))
        return out


class DecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.multihead_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.linear1 = nn.Linear(d, ff)
        self.linear2 = nn.Linear(ff, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(self, tgt: Tensor, memory: Tensor, pos: Tensor, query_pos: Tensor) -> Tensor:
        q = k = tgt + query_pos
        tgt = self.norm1(tgt + self.dropout1(self.self_attn(q, k, tgt)[0]))
        attn = self.multihead_attn(tgt + query_pos, memory + pos, memory)[0]
        tgt = self.norm2(tgt + self.dropout2(attn))
        ff = self.linear2(self.dropout(torch.relu(self.linear1(tgt))))
        out: Tensor = self.norm3(tgt + self.dropout3(ff))
        return out


class TransformerEncoder(nn.Module):
    def __init__(self, n: int, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(d, heads, ff, dropout) for _ in range(n))

    def forward(self, src: Tensor, pos: Tensor | None, pad_mask: Tensor | None = None) -> Tensor:
        for layer in self.layers:
            src = layer(src, pos, pad_mask)
        return src


class TransformerDecoder(nn.Module):
    """Every layer feeds the next; the output is the last layer's, normalised (the act#52 fix)."""

    def __init__(self, n: int, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(d, heads, ff, dropout) for _ in range(n))
        self.norm = nn.LayerNorm(d)

    def forward(self, tgt: Tensor, memory: Tensor, pos: Tensor, query_pos: Tensor) -> Tensor:
        for layer in self.layers:
            tgt = layer(tgt, memory, pos, query_pos)
        result: Tensor = self.norm(tgt)
        return result


class Transformer(nn.Module):
    def __init__(self, cfg: ActConfig) -> None:
        super().__init__()
        d = cfg.hidden_dim
        self.encoder = TransformerEncoder(cfg.enc_layers, d, cfg.n_heads, cfg.ff_dim, cfg.dropout)
        self.decoder = TransformerDecoder(cfg.dec_layers, d, cfg.n_heads, cfg.ff_dim, cfg.dropout)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, src: Tensor, pos: Tensor, query: Tensor) -> Tensor:
        """``src``/``pos``: (S, B, d) memory tokens and their positions; ``query``: (Q, d). Returns (B, Q, d)."""
        memory = self.encoder(src, pos)
        query_pos = query.unsqueeze(1).expand(-1, src.shape[1], -1)
        tgt = torch.zeros_like(query_pos)
        result: Tensor = self.decoder(tgt, memory, pos, query_pos).transpose(0, 1)
        return result


def sine_table(n: int, d: int) -> Tensor:
    """1-D sinusoidal position table (n, d), as ACT's ``get_sinusoid_encoding_table``."""
    pos = torch.arange(n, dtype=torch.float64).unsqueeze(1)
    i = torch.arange(d, dtype=torch.float64).unsqueeze(0)
    angle = pos / torch.pow(10000.0, 2 * torch.div(i, 2, rounding_mode="floor") / d)
    table = torch.where(i.long() % 2 == 0, torch.sin(angle), torch.cos(angle))
    return table.float()


def sine_2d(h: int, w: int, d: int) -> Tensor:
    """DETR's normalised 2-D sine position embedding for an h x w feature map: (d, h, w)."""
    half = d // 2
    y = torch.arange(1, h + 1, dtype=torch.float32).unsqueeze(1).expand(h, w) / (h + 1e-6) * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32).unsqueeze(0).expand(h, w) / (w + 1e-6) * 2 * math.pi
    dim_t = 10000.0 ** (2 * (torch.arange(half, dtype=torch.float32) // 2) / half)
    px, py = x[..., None] / dim_t, y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=3).flatten(2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=3).flatten(2)
    return torch.cat((py, px), dim=2).permute(2, 0, 1)


# --------------------------------------------------------------------------- ACT


class ACT(nn.Module):
    """The policy network. Inputs are normalised (see :mod:`.stats`); images are RGB in [0, 1].

    ``images`` (B, n_cams, 3, H, W), ``proprio`` (B, 17), ``torque`` (B, 14) or None when torque is off,
    ``actions`` (B, chunk, 17) and ``is_pad`` (B, chunk) during training only.
    """

    vae_pos_table: Tensor
    image_pos: Tensor
    image_mean: Tensor
    image_std: Tensor

    def __init__(self, cfg: ActConfig) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        d = cfg.hidden_dim
        self.backbone = ResNet18(cfg.backbone_width)  # shared by every camera
        self.input_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.transformer = Transformer(cfg)
        self.query_embed = nn.Embedding(cfg.chunk, d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        self.input_proj_robot_state = nn.Linear(cfg.proprio_dim, d)
        n_extra = 3 if cfg.use_torque else 2  # latent, proprio (, torque)
        self.additional_pos_embed = nn.Embedding(n_extra, d)
        # CVAE encoder (training only): [CLS, proprio, (torque,) actions...] -> mu, logvar
        self.vae_encoder = TransformerEncoder(cfg.vae_enc_layers, d, cfg.n_heads, cfg.ff_dim, cfg.dropout)
        self.cls_embed = nn.Embedding(1, d)
        self.encoder_action_proj = nn.Linear(cfg.action_dim, d)
        self.encoder_joint_proj = nn.Linear(cfg.proprio_dim, d)
        self.latent_proj = nn.Linear(d, 2 * cfg.latent_dim)
        self.latent_out_proj = nn.Linear(cfg.latent_dim, d)
        if cfg.use_torque:
            self.encoder_torque_proj = nn.Linear(cfg.torque_dim, d)
            self.input_proj_torque = nn.Linear(cfg.torque_dim, d)
        n_head_tokens = n_extra  # CLS, proprio (, torque)
        self.register_buffer("vae_pos_table", sine_table(n_head_tokens + cfg.chunk, d), persistent=False)
        fh, fw = (-(-cfg.image_hw[0] // 32), -(-cfg.image_hw[1] // 32))
        self.register_buffer("image_pos", sine_2d(fh, fw, d), persistent=False)
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def param_groups(self, lr: float, backbone_lr: float, weight_decay: float) -> list[dict[str, Any]]:
        """AdamW groups: the backbone gets its own learning rate (tab:app_train)."""
        bb = [p for p in self.backbone.parameters() if p.requires_grad]
        ids = {id(p) for p in bb}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in ids]
        return [
            {"params": rest, "lr": lr, "weight_decay": weight_decay},
            {"params": bb, "lr": backbone_lr, "weight_decay": weight_decay},
        ]

    def encode_latent(
        self, proprio: Tensor, torque: Tensor | None, actions: Tensor, is_pad: Tensor
    ) -> tuple[Tensor, Tensor]:
        """CVAE posterior q(z | proprio, torque, actions): (mu, logvar), each (B, latent)."""
        b = proprio.shape[0]
        tokens = [self.cls_embed.weight.unsqueeze(0).expand(b, -1, -1), self.encoder_joint_proj(proprio).unsqueeze(1)]
        if self.cfg.use_torque:
            assert torque is not None
            tokens.append(self.encoder_torque_proj(torque).unsqueeze(1))
        head = len(tokens)
        tokens.append(self.encoder_action_proj(actions))
        x = torch.cat(tokens, dim=1).transpose(0, 1)  # (S, B, d)
        pad = torch.cat([torch.zeros(b, head, dtype=torch.bool, device=is_pad.device), is_pad], dim=1)
        pos = self.vae_pos_table[: x.shape[0]].unsqueeze(1)
        out = self.vae_encoder(x, pos, pad)[0]
        stats = self.latent_proj(out)
        return stats[:, : self.cfg.latent_dim], stats[:, self.cfg.latent_dim :]

    def image_tokens(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Backbone on every camera (shared weights), features side by side as in ACT: (S, B, d) twice."""
        b, n, c, h, w = images.shape
        x = (images.reshape(b * n, c, h, w) - self.image_mean) / self.image_std
        feat = self.input_proj(self.backbone(x))  # (B*n, d, fh, fw)
        _, d, fh, fw = feat.shape
        feat = feat.reshape(b, n, d, fh, fw).permute(0, 2, 3, 1, 4).reshape(b, d, fh, n * fw)
        pos = self.image_pos[:, :fh, :fw].repeat(1, 1, n)
        return feat.flatten(2).permute(2, 0, 1), pos.flatten(1).t().unsqueeze(1).expand(-1, b, -1)

    def decode(self, z: Tensor, images: Tensor, proprio: Tensor, torque: Tensor | None) -> Tensor:
        """Action chunk (B, chunk, action_dim) from a latent and the observation."""
        src, pos = self.image_tokens(images)
        extra = [self.latent_out_proj(z), self.input_proj_robot_state(proprio)]
        if self.cfg.use_torque:
            assert torque is not None
            extra.append(self.input_proj_torque(torque))
        extra_t = torch.stack(extra, dim=0)  # (n_extra, B, d)
        extra_pos = self.additional_pos_embed.weight.unsqueeze(1).expand(-1, src.shape[1], -1)
        hs = self.transformer(torch.cat([extra_t, src]), torch.cat([extra_pos, pos]), self.query_embed.weight)
        out: Tensor = self.action_head(hs)
        return out

    def forward(
        self,
        images: Tensor,
        proprio: Tensor,
        torque: Tensor | None = None,
        actions: Tensor | None = None,
        is_pad: Tensor | None = None,
        noise: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Training (actions given): z from the posterior (``noise``: its N(0, I) draw). Inference: z = 0."""
        if not self.cfg.use_torque:
            torque = None
        elif torque is None:
            raise ValueError("this ACT was built with use_torque=True and needs a torque input")
        b = proprio.shape[0]
        mu = logvar = None
        if actions is not None:
            if is_pad is None:
                is_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
            mu, logvar = self.encode_latent(proprio, torque, actions, is_pad)
            eps = torch.randn_like(mu) if noise is None else noise
            z = mu + eps * torch.exp(0.5 * logvar)
        else:
            z = torch.zeros(b, self.cfg.latent_dim, device=proprio.device, dtype=proprio.dtype)
        return self.decode(z, images, proprio, torque), mu, logvar


def act_loss(
    pred: Tensor, target: Tensor, is_pad: Tensor, mu: Tensor, logvar: Tensor, kl_weight: float
) -> dict[str, Tensor]:
    """ACT's objective: L1 over the real (unpadded) steps of the chunk, plus kl_weight x KL(q(z) || N(0, I))."""
    # Padded steps count zero and the mean runs over the whole chunk, as in ACT: the loss is then a plain mean
    # over samples, so DDP's average of per-rank losses equals the single-process loss exactly.
    valid = (~is_pad).unsqueeze(-1).to(pred.dtype)
    l1 = ((pred - target).abs() * valid).mean()
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()
    return {"loss": l1 + kl_weight * kl, "l1": l1, "kl": kl}


def build(cfg: ActConfig, backbone_weights: str | Path | None = None) -> ACT:
    """The model, with the backbone from a local torchvision file or (saying so) random initialisation."""
    model = ACT(cfg)
    if backbone_weights:
        load_backbone_weights(model.backbone, backbone_weights)
    else:
        log.warning("backbone: random initialisation (no --backbone-weights file given)")
    return model


def describe(cfg: ActConfig) -> str:
    return json.dumps(cfg.to_json(), sort_keys=True)
