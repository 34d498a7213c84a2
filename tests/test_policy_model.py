"""ACT model: shapes, masking, torque on/off, every decoder layer used, torchvision-compatible backbone."""

from __future__ import annotations

import logging
from dataclasses import replace

import pytest

torch = pytest.importorskip("torch")

from tripilot.services.policy.model import ACT, TINY, ActConfig, ResNet18, act_loss, build  # noqa: E402

CFG = replace(TINY, dropout=0.0)


def _inputs(cfg: ActConfig, b: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_hw
    return {
        "images": torch.rand(b, len(cfg.cameras), 3, h, w, generator=g),
        "proprio": torch.randn(b, cfg.proprio_dim, generator=g),
        "torque": torch.randn(b, cfg.torque_dim, generator=g),
        "actions": torch.randn(b, cfg.chunk, cfg.action_dim, generator=g),
        "is_pad": torch.zeros(b, cfg.chunk, dtype=torch.bool),
        "noise": torch.randn(b, cfg.latent_dim, generator=g),
    }


def test_shapes_train_and_inference() -> None:
    torch.manual_seed(0)
    model = ACT(CFG).eval()
    x = _inputs(CFG, b=3)
    pred, mu, logvar = model(**x)
    assert pred.shape == (3, CFG.chunk, 17)
    assert mu is not None and logvar is not None and mu.shape == (3, CFG.latent_dim) == logvar.shape
    pred0, mu0, _ = model(x["images"], x["proprio"], x["torque"])
    assert pred0.shape == (3, CFG.chunk, 17) and mu0 is None
    with pytest.raises(ValueError, match="torque"):
        model(x["images"], x["proprio"])


def test_padded_steps_do_not_count_in_the_loss() -> None:
    torch.manual_seed(0)
    model = ACT(CFG).eval()
    x = _inputs(CFG)
    x["is_pad"][:, CFG.chunk // 2 :] = True
    pred, mu, logvar = model(**x)
    base = act_loss(pred, x["actions"], x["is_pad"], mu, logvar, 10.0)
    garbage = x["actions"].clone()
    garbage[:, CFG.chunk // 2 :] += 1e3  # targets under the padding are meaningless
    # The CVAE encoder masks padded action tokens too, so the latent (and the prediction) is unchanged.
    pred2, mu2, logvar2 = model(**{**x, "actions": garbage})
    torch.testing.assert_close(mu2, mu)
    torch.testing.assert_close(pred2, pred)
    assert torch.equal(act_loss(pred2, garbage, x["is_pad"], mu2, logvar2, 10.0)["l1"], base["l1"])
    unpadded = act_loss(pred, garbage, torch.zeros_like(x["is_pad"]), mu, logvar, 10.0)["l1"]
    assert unpadded > 100 * base["l1"]
    assert torch.allclose(base["loss"], base["l1"] + 10.0 * base["kl"])


def test_torque_off_is_plain_act() -> None:
    on, off = ACT(CFG), ACT(replace(CFG, use_torque=False))
    on_keys, off_keys = set(on.state_dict()), set(off.state_dict())
    torque_only = {k for k in on_keys if "torque" in k}
    assert torque_only == {
        "encoder_torque_proj.weight",
        "encoder_torque_proj.bias",
        "input_proj_torque.weight",
        "input_proj_torque.bias",
    }
    assert off_keys == on_keys - torque_only, "plain ACT has exactly the torque model's parameters minus torque's"
    # The original ACT's module names (detr_vae.DETRVAE), so plain-ACT weights map one to one.
    for name in (
        "cls_embed",
        "encoder_action_proj",
        "encoder_joint_proj",
        "latent_proj",
        "latent_out_proj",
        "input_proj",
        "input_proj_robot_state",
        "query_embed",
        "action_head",
        "additional_pos_embed",
    ):
        assert any(k.startswith(name + ".") for k in off_keys), name
    assert off.additional_pos_embed.weight.shape[0] == 2 and on.additional_pos_embed.weight.shape[0] == 3
    # Same weights, built twice as plain ACT: the same outputs; and torque never reaches a plain model.
    torch.manual_seed(1)
    a = ACT(replace(CFG, use_torque=False)).eval()
    b = ACT(replace(CFG, use_torque=False)).eval()
    b.load_state_dict(a.state_dict(), strict=True)
    x = _inputs(CFG)
    out_a = a(x["images"], x["proprio"], x["torque"], x["actions"], x["is_pad"], x["noise"])[0]
    out_b = b(x["images"], x["proprio"], None, x["actions"], x["is_pad"], x["noise"])[0]
    other = a(x["images"], x["proprio"], x["torque"] * 50, x["actions"], x["is_pad"], x["noise"])[0]
    assert torch.equal(out_a, out_b) and torch.equal(out_a, other)
    # ...while the torque model's prediction (and latent) do depend on torque.
    torch.manual_seed(1)
    t = ACT(CFG).eval()
    p1, mu1, _ = t(**x)
    p2, mu2, _ = t(**{**x, "torque": x["torque"] * 50})
    assert not torch.allclose(p1, p2) and not torch.allclose(mu1, mu2)
    p3 = t(x["images"], x["proprio"], x["torque"] * 50)[0]
    assert not torch.allclose(t(x["images"], x["proprio"], x["torque"])[0], p3), "torque reaches the decoder"


@pytest.mark.parametrize("layers", [1, 3])
def test_every_decoder_layer_reaches_the_output(layers: int) -> None:
    torch.manual_seed(0)
    model = ACT(replace(CFG, dec_layers=layers)).eval()
    assert len(model.transformer.decoder.layers) == layers
    x = _inputs(CFG)
    pred, mu, logvar = model(**x)
    act_loss(pred, x["actions"], x["is_pad"], mu, logvar, 10.0)["loss"].backward()
    for i, layer in enumerate(model.transformer.decoder.layers):
        # (Layer 0's self-attention value weights see the all-zero target of DETR's decoder: no gradient there.)
        for name in (
            "multihead_attn.in_proj_weight",
            "multihead_attn.out_proj.weight",
            "linear1.weight",
            "linear2.weight",
            "norm3.weight",
        ):
            g = layer.get_parameter(name).grad
            assert g is not None and g.abs().sum() > 0, f"decoder layer {i}: {name} has no gradient"
    # Perturbing the first layer (the only one the original ACT used) and the last both change the output.
    for layer in (model.transformer.decoder.layers[0], model.transformer.decoder.layers[-1]):
        with torch.no_grad():
            before = model(x["images"], x["proprio"], x["torque"])[0]
            delta = 0.5 * torch.randn_like(layer.linear2.weight)  # (a uniform shift would be normalised away)
            layer.linear2.weight.add_(delta)
            after = model(x["images"], x["proprio"], x["torque"])[0]
            layer.linear2.weight.sub_(delta)
        assert not torch.allclose(before, after)


# torchvision.models.resnet18().state_dict(): 122 tensors; a sample of names and shapes, written out here
# because torchvision does not import beside this torch build.
TORCHVISION_SAMPLE = {
    "conv1.weight": (64, 3, 7, 7),
    "bn1.running_var": (64,),
    "bn1.num_batches_tracked": (),
    "layer1.0.conv1.weight": (64, 64, 3, 3),
    "layer2.0.downsample.0.weight": (128, 64, 1, 1),
    "layer2.0.downsample.1.running_mean": (128,),
    "layer3.1.bn2.weight": (256,),
    "layer4.0.conv1.weight": (512, 256, 3, 3),
    "layer4.1.conv2.weight": (512, 512, 3, 3),
    "fc.weight": (1000, 512),
    "fc.bias": (1000,),
}


def _torchvision_like_state() -> dict:
    state = {
        k: torch.randn(v.shape) if v.is_floating_point() else v.clone() for k, v in ResNet18().state_dict().items()
    }
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    return state


def test_backbone_has_torchvision_names_and_loads_a_weight_file(tmp_path, caplog) -> None:
    from safetensors.torch import save_file

    state = _torchvision_like_state()
    assert len(state) == 122
    for k, shape in TORCHVISION_SAMPLE.items():
        assert tuple(state[k].shape) == shape, k
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(state, path)  # torchvision publishes a plain state dict like this
    model = build(CFG_PAPER_BACKBONE, backbone_weights=path)
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, state[k]), k
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "r18.safetensors"))
    build(CFG_PAPER_BACKBONE, backbone_weights=tmp_path / "r18.safetensors")
    broken = dict(state)
    del broken["layer3.0.conv1.weight"]
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(ValueError, match="missing"):
        build(CFG_PAPER_BACKBONE, backbone_weights=tmp_path / "broken.pth")
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        build(CFG_PAPER_BACKBONE, backbone_weights=tmp_path / "absent.pth")
    with caplog.at_level(logging.WARNING):
        build(CFG_PAPER_BACKBONE)
    assert "random initialisation" in caplog.text


CFG_PAPER_BACKBONE = replace(CFG, backbone_width=64)


def test_backbone_is_shared_across_cameras() -> None:
    model = ACT(CFG)
    n_backbones = sum(isinstance(mod, ResNet18) for mod in model.modules())
    assert n_backbones == 1
    x = _inputs(CFG, b=1)
    tokens, pos = model.image_tokens(x["images"])
    fh, fw = -(-CFG.image_hw[0] // 32), -(-CFG.image_hw[1] // 32)
    assert tokens.shape == (fh * fw * len(CFG.cameras), 1, CFG.hidden_dim) and pos.shape == tokens.shape


def test_paper_config_defaults() -> None:
    cfg = ActConfig()
    assert (cfg.hidden_dim, cfg.n_heads, cfg.ff_dim, cfg.enc_layers, cfg.dec_layers) == (512, 8, 3200, 4, 7)
    assert (cfg.dropout, cfg.latent_dim, cfg.kl_weight, cfg.action_dim, cfg.proprio_dim) == (0.1, 32, 10.0, 17, 17)
    with pytest.raises(ValueError, match="chunk"):
        replace(cfg, chunk=0).validate()
