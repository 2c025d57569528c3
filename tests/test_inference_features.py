"""Dense features: preprocessing geometry, the weight-free filter bank, and the DINOv2 loader
(exercised with a tiny DINOv2 built here, random weights, laid out as torch.hub caches it)."""

import numpy as np
import pytest
import torch

from proto.messages import CameraModel
from services.inference.dinov2_backbone import CHECKPOINT_NAME, CheckpointMissing, Dinov2Backbone, load_dinov2
from services.inference.features import Dinov2Extractor, FilterBankExtractor, Geometry
from services.inference.service import Settings, build_extractor
from services.simulator.textures import render


def _camera(w, h, cx=None, cy=None):
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    return CameraModel(
        width=w,
        height=h,
        fx=300.0,
        fy=310.0,
        cx=(w - 1) / 2 if cx is None else cx,
        cy=(h - 1) / 2 if cy is None else cy,
        T_world_camera=[float(v) for v in pose.ravel()],
    )


def _project(cam, p):
    return cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy


@pytest.mark.parametrize("size", [(224, 224), (240, 320), (480, 360), (100, 150)])
def test_camera_follows_resize_crop_and_downscale(size):
    h, w = size
    g = Geometry.of(h, w, resize=224, crop=224, out=56)
    cam = _camera(w, h, cx=w / 2 - 3.0, cy=h / 2 + 5.0)
    out = g.camera(cam)
    assert (out.width, out.height) == (56, 56) and out.T_world_camera == cam.T_world_camera
    # A point seen at input pixel (u, v) is seen where the same pixel lands in the output grid.
    sx, sy = g.resized_w / w, g.resized_h / h
    for p in ([0.1, -0.05, 2.0], [-0.2, 0.1, 3.0], [0.0, 0.0, 1.0]):
        u, v = _project(cam, p)
        uc, vc = (u + 0.5) * sx - 0.5 - g.x0, (v + 0.5) * sy - 0.5 - g.y0
        expected = ((uc + 0.5) * 56 / 224 - 0.5, (vc + 0.5) * 56 / 224 - 0.5)
        assert np.allclose(_project(out, p), expected, atol=1e-9)
    # The optical centre of a centred camera is the centre of a centred crop.
    centred = g.camera(_camera(w, h))
    assert abs(centred.cx - 27.5) <= 0.5 and abs(centred.cy - 27.5) <= 0.5


def test_crop_keeps_the_centre_and_drops_the_sides():
    img = np.zeros((240, 320, 3), np.uint8)
    img[:, :20] = 255  # a bar inside what the centre crop drops
    img[110:130, 150:170] = 128
    x = Geometry.of(240, 320, 224, 224, 56).crop_image(img)
    assert x.shape == (1, 3, 224, 224)
    assert float(x[..., :, :5].max()) < 0.05
    assert float(x[..., 112, 112].mean()) == pytest.approx(128 / 255, abs=0.02)


def test_filter_bank_features_and_separation_of_simulator_textures():
    fb = FilterBankExtractor()
    tiles = {f: [np.tile(render(f, s), (2, 2, 1))[:224, :224] for s in range(3)] for f in ("grass", "snow", "gravel")}
    feats = {f: [fb(t) for t in ts] for f, ts in tiles.items()}
    one = feats["grass"][0]
    assert one.shape == (fb.feature_dim, 56, 56) and one.dtype == np.float32 and np.isfinite(one).all()
    assert float(np.abs(one).max()) < 10  # fixed scalings keep channels near unit range
    means = {f: np.stack([x.mean(axis=(1, 2)) for x in fs]) for f, fs in feats.items()}
    spread = max(float(np.linalg.norm(m - m.mean(0), axis=1).max()) for m in means.values())
    for a in means:
        for b in means:
            if a < b:
                gap = float(np.linalg.norm(means[a].mean(0) - means[b].mean(0)))
                assert gap > 3 * spread, (a, b, gap, spread)
    with pytest.raises(ValueError):
        fb(np.zeros((10, 10), np.uint8))


@pytest.mark.parametrize(("resize", "crop", "out"), [(225, 225, 45), (120, 101, 37), (64, 25, 4)])
def test_filter_bank_takes_any_size_the_settings_accept(resize, crop, out):
    settings = Settings(resize=resize, crop=crop, resolution=out)
    extractor = build_extractor(settings)
    features = extractor(np.tile(render("gravel", 0), (2, 2, 1))[:200, :260])
    assert features.shape == (extractor.feature_dim, out, out) and np.isfinite(features).all()


def test_filter_bank_refuses_sizes_below_its_blur_radius():
    with pytest.raises(ValueError, match="crop 24 must exceed"):
        build_extractor(Settings(resize=24, crop=24, resolution=8))  # the service cannot start
    with pytest.raises(ValueError, match="out 3 must exceed"):  # below what the settings allow anyway
        FilterBankExtractor(resize=64, crop=64, out=3)


def test_sizes_that_do_not_nest_are_refused_in_the_names_of_the_settings(monkeypatch):
    monkeypatch.setenv("PTP_INFERENCE_CROP", "300")
    with pytest.raises(ValueError, match="need resolution <= crop <= resize, got resolution=56 crop=300 resize=224"):
        Settings()
    with pytest.raises(ValueError, match="need resolution <= crop <= resize, got resolution=300 crop=224 resize=224"):
        Settings(_cli_parse_args=["--resolution", "300", "--crop", "224"])
    assert Settings(resize=300, resolution=256).crop == 300


def test_a_dinov2_path_with_the_filter_bank_is_refused_not_ignored(monkeypatch, tmp_path):
    refused = "dinov2_path is given but backend is filterbank, which reads no checkpoint"
    with pytest.raises(ValueError, match=refused):
        Settings(_cli_parse_args=["--dinov2-path", str(tmp_path)])
    monkeypatch.setenv("PTP_INFERENCE_DINOV2_PATH", str(tmp_path))
    with pytest.raises(ValueError, match=refused):
        Settings()
    assert Settings(backend="dinov2").dinov2_path == tmp_path
    monkeypatch.delenv("PTP_INFERENCE_DINOV2_PATH")
    assert Settings().dinov2_path is None  # the default is no path given


def _tiny_dinov2(patch=14, dim=64, depth=2, pos_grid=4):
    torch.manual_seed(0)
    net = Dinov2Backbone(patch_size=patch, embed_dim=dim, depth=depth, mlp_hidden=4 * dim, pos_grid=pos_grid)
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.02)
    return net


def test_dinov2_loads_from_a_torch_hub_directory(tmp_path):
    net = _tiny_dinov2()
    (tmp_path / "checkpoints").mkdir()
    torch.save(net.state_dict(), tmp_path / "checkpoints" / CHECKPOINT_NAME)
    loaded = load_dinov2(tmp_path)
    x = torch.randn(1, 3, 56, 70)
    assert torch.equal(net.patch_tokens(x), loaded.patch_tokens(x))  # (4 x 5 grid: pos_embed interpolated)

    settings = Settings(backend="dinov2", dinov2_path=tmp_path, crop=70, resize=70, resolution=28)
    ext = build_extractor(settings)
    assert isinstance(ext, Dinov2Extractor) and ext.feature_dim == 64
    feats = ext(np.random.default_rng(0).integers(0, 256, (90, 120, 3), dtype=np.uint8))
    assert feats.shape == (64, 28, 28) and np.isfinite(feats).all()


def test_dinov2_matches_the_reference_token_layout():
    # At the checkpoint's own grid the position embedding is used as stored, and the output is
    # the final LayerNorm of the patch tokens (DINOv2's x_norm_patchtokens).
    net = _tiny_dinov2(pos_grid=3)
    x = torch.randn(2, 3, 42, 42)
    tokens = net.patch_tokens(x)
    assert tokens.shape == (2, 9, 64)
    t = net.patch_embed(x)
    t = torch.cat((net.cls_token.expand(2, -1, -1), t), 1) + net.pos_embed
    for blk in net.blocks:
        t = blk(t)
    assert torch.allclose(tokens, net.norm(t)[:, 1:])
    # The attention against torch's own multi-head attention: the qkv layout, head split and
    # scale of DINOv2's (timm's) blocks are nn.MultiheadAttention's in_proj, heads and 1/sqrt(d).
    attn = _tiny_dinov2(dim=128, depth=1).blocks[0].attn  # two heads
    reference = torch.nn.MultiheadAttention(128, attn.heads, batch_first=True)
    with torch.no_grad():
        reference.in_proj_weight.copy_(attn.qkv.weight)
        reference.in_proj_bias.copy_(attn.qkv.bias)
        reference.out_proj.weight.copy_(attn.proj.weight)
        reference.out_proj.bias.copy_(attn.proj.bias)
        x_tokens = torch.randn(2, 10, 128)
        assert attn.heads == 2
        assert torch.allclose(attn(x_tokens), reference(x_tokens, x_tokens, x_tokens, need_weights=False)[0], atol=1e-5)


def test_missing_dinov2_checkpoint_says_where_and_how(tmp_path):
    with pytest.raises(CheckpointMissing) as info:
        build_extractor(Settings(backend="dinov2", dinov2_path=tmp_path / "hub"))
    text = str(info.value)
    assert str(tmp_path / "hub" / CHECKPOINT_NAME) in text
    assert "dl.fbaipublicfiles.com" in text and "PTP_INFERENCE_DINOV2_PATH" in text
    (tmp_path / "hf").mkdir()
    (tmp_path / "hf" / "config.json").write_text("{}")
    with pytest.raises(CheckpointMissing, match="transformers"):
        load_dinov2(tmp_path / "hf")
    renamed = tmp_path / "dinov2_vits14.pt"  # a checkpoint file by another name is taken as it is
    torch.save(_tiny_dinov2().state_dict(), renamed)
    assert load_dinov2(renamed).embed_dim == 64
    bad = tmp_path / "bad.pth"
    # Text, and a pickle whose memo lookup failed as a bare `KeyError: 105`: one line naming the file,
    # not torch's unpickling text, whose advice to load with weights_only=False would run the file's code.
    for content in (b"not a checkpoint", b"\x80\x02h\x69."):
        bad.write_bytes(content)
        with pytest.raises(
            ValueError, match=f"^{bad}: not a DINOv2 ViT-S/14 checkpoint \\(torch cannot load it"
        ) as info:
            load_dinov2(bad)
        assert "\n" not in str(info.value) and "weights_only" not in str(info.value)
    torch.save([1, 2], bad)  # a readable file of something else
    with pytest.raises(ValueError, match=f"^{bad}: not a DINOv2 ViT-S/14 checkpoint in the facebookresearch layout"):
        load_dinov2(bad)
    state = _tiny_dinov2().state_dict()
    state["register_tokens"] = torch.zeros(1, 4, 64)  # the dinov2_vits14_reg4 layout
    torch.save(state, bad)
    with pytest.raises(ValueError, match=f"^{bad}: not a plain DINOv2 ViT checkpoint.*register_tokens"):
        load_dinov2(bad)


@pytest.mark.parametrize("size", [(480, 640), (100, 150), (224, 224)])
@pytest.mark.parametrize("resize, crop, out", [(224, 224, 56), (256, 224, 56), (225, 225, 45)])
def test_image_content_lands_in_the_features_where_their_camera_model_puts_it(size, resize, crop, out):
    # A bright square's lightness centroid in the feature map against the output camera's projection
    # of its centre: the resize, crop and pooling must move content as camera() moves intrinsics.
    h, w = size
    extractor = FilterBankExtractor(resize=resize, crop=crop, out=out)
    centroid, expected = _square_in_features(extractor, h, w, (0.55, 0.45), 6 if min(h, w) > 200 else 3)
    np.testing.assert_allclose(centroid, expected, atol=0.15)


def _square_in_features(extractor, h: int, w: int, at: tuple[float, float], r: int):
    """A bright square centred at the fraction `at` (x, y) of an h x w image: the centroid of the
    first feature channel above its minimum, and where the output camera projects its centre."""
    unit = CameraModel(width=w, height=h, fx=1, fy=1, cx=0, cy=0, T_world_camera=list(np.eye(4).ravel()))
    cam = extractor.geometry(h, w).camera(unit)  # pixel u of the input lies at fx * u + cx of the output
    u, v = int(w * at[0]), int(h * at[1])
    image = np.zeros((h, w, 3), np.uint8)
    image[v - r : v + r + 1, u - r : u + r + 1] = 255
    channel = extractor(image)[0]
    channel -= channel.min()
    rows, cols = np.mgrid[: channel.shape[0], : channel.shape[1]]
    centroid = np.array([(channel * cols).sum(), (channel * rows).sum()]) / channel.sum()
    return centroid, np.array([cam.fx * u + cam.cx, cam.fy * v + cam.cy])


class _PatchMeanBackbone(torch.nn.Module):
    """A stand-in for DINOv2 with its interface: each token is its patch's mean colour, in the
    row-major token order of DINOv2's patch embedding; it keeps the input it was given."""

    patch_size, embed_dim = 14, 3

    def patch_tokens(self, x):
        self.seen = x
        return torch.nn.functional.avg_pool2d(x, self.patch_size).flatten(2).transpose(1, 2)


def test_dinov2_input_is_imagenet_normalised():
    # DINOv2 was trained on ImageNet-normalised images: a grey 128 must reach it as (0.502 - mean) / std.
    backbone = _PatchMeanBackbone()
    Dinov2Extractor(backbone, resize=56, crop=56, out=28)(np.full((60, 80, 3), 128, np.uint8))
    expected = (128 / 255 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    seen = backbone.seen[0].numpy()
    np.testing.assert_allclose(seen, np.broadcast_to(expected[:, None, None], seen.shape), rtol=1e-5)


@pytest.mark.parametrize("size", [(480, 640), (150, 100)])
def test_dinov2_features_land_where_their_camera_model_puts_them(size):
    # As the filter-bank test: a bright square's centroid in the feature map against the output
    # camera's projection of its centre, here through the token grid (patch rows stay rows).
    h, w = size
    extractor = Dinov2Extractor(_PatchMeanBackbone(), resize=224, crop=224, out=56)
    centroid, expected = _square_in_features(extractor, h, w, (0.6, 0.35), max(h, w) // 16)
    assert abs(expected[0] - expected[1]) > 5  # off the diagonal: swapped rows and columns show
    np.testing.assert_allclose(centroid, expected, atol=0.5)


def test_dinov2_position_embedding_is_interpolated_as_a_grid():
    # The stored (1 + m*m, C) embedding is an m x m grid, row-major; another token grid gets its
    # bicubic resampling (DINOv2's interpolate_pos_encoding), rows to rows and columns to columns.
    net, m = _tiny_dinov2(pos_grid=4), 4
    assert torch.equal(net._pos_embed(m, m), net.pos_embed)  # the checkpoint's own grid: as stored
    grid = net.pos_embed[0, 1:].detach().reshape(m, m, -1)  # (row, column, C)
    gh, gw = 3, 6
    reference = torch.nn.functional.interpolate(
        grid.permute(2, 0, 1)[None], scale_factor=((gh + 0.1) / m, (gw + 0.1) / m), mode="bicubic"
    )[0]  # (C, gh, gw)
    got = net._pos_embed(gh, gw).detach()
    assert got.shape == (1, 1 + gh * gw, 64)
    assert torch.equal(got[0, 0], net.pos_embed[0, 0].detach())  # the class token's is not resampled
    torch.testing.assert_close(got[0, 1:].reshape(gh, gw, -1), reference.permute(1, 2, 0))
    # Independent of the resampler: a channel that varies along rows only still does.
    with torch.no_grad():
        net.pos_embed[0, 1:, 0] = torch.arange(m).repeat_interleave(m).float()  # = row index
    by_row = net._pos_embed(gh, gw)[0, 1:, 0].detach().reshape(gh, gw)
    assert torch.allclose(by_row, by_row[:, :1].expand(gh, gw)) and bool((by_row.diff(dim=0) > 0).all())
