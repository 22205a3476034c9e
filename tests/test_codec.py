"""Frame codecs: exact round trips on real episodes, valid decoded grids from any tensor, and the
network pieces that changed with them (2D convolutions per frame, FiLM)."""

import numpy as np
import pytest
import torch

from ucap.core.errors import UcapError
from ucap.data import GenerationConfig, generate, open_dataset
from ucap.data.windows import WindowLoader
from ucap.models.planner.codec import get_codec
from ucap.models.planner.unet import FrameConv, UNet3D, UNetConfig
from ucap.world import frames

torch.set_num_threads(1)


@pytest.fixture(scope="module", params=["goto-distractor", "goto-distractor-large"])
def windows(request, tmp_path_factory):
    """Real windows of 4 frames; the maze has doors that open and an agent standing in doorways."""
    root = tmp_path_factory.mktemp("codec")
    path = generate(GenerationConfig(request.param, "standard", 24, block_size=24), root / "d.zarr", workers=1)
    loader = WindowLoader(open_dataset(path), batch_size=64, window=4, seed=0, every_start=True, drop_last=False)
    return np.concatenate([b["frames"] for b in loader])


@pytest.mark.parametrize("name", ["raw", "onehot", "field"])
def test_round_trip_is_exact_on_real_episodes(windows, name):
    codec = get_codec(name)
    target = codec.encode_target(windows[:, 1:])
    assert target.shape == (len(windows), codec.channels, 3, *windows.shape[2:4])
    assert codec.encode_context(windows[:, 0]).shape == (len(windows), codec.context_channels, *windows.shape[2:4])
    decoded = codec.decode(target, windows[:, 0])
    if name == "raw":
        assert np.array_equal(decoded, windows[:, 1:])
    else:  # exact, except the colour of a door the agent stood in at the start (frames hide it)
        assert all(frames.same_ignoring_hidden(a, b) for a, b in zip(decoded.reshape(-1, *decoded.shape[2:]),
                                                                     windows[:, 1:].reshape(-1, *decoded.shape[2:])))


@pytest.mark.parametrize("name", ["onehot", "field"])
def test_any_generated_tensor_decodes_to_a_valid_grid_with_the_real_layout(windows, name):
    codec = get_codec(name)
    current = windows[:32, 0]
    noise = torch.randn(32, codec.channels, 3, *current.shape[1:3]) * 3
    for plan, start in zip(codec.decode(noise, current), current):
        for frame in plan:
            assert frames.is_valid(frame) and frames.static_layout_kept(frame, start)


def test_field_decoding_averages_noise_away(windows):
    codec = get_codec("field")
    target = codec.encode_target(windows[:, 1:])
    noisy = target + 0.1 * torch.randn(target.shape, generator=torch.Generator().manual_seed(0))
    assert np.array_equal(codec.decode(noisy, windows[:, 0]), codec.decode(target, windows[:, 0]))


def test_codecs_reject_bad_grids():
    bad = np.zeros((1, 8, 8, 3), np.uint8)
    bad[0, 0, 0, 0] = 42
    with pytest.raises(UcapError, match="unknown"):
        get_codec("onehot").encode_context(bad)
    with pytest.raises(UcapError, match="exactly one agent"):
        get_codec("field").encode_target(np.ones((1, 1, 8, 8, 3), np.uint8))
    with pytest.raises(UcapError, match="unknown frame codec"):
        get_codec("jpeg")


def test_frame_conv_is_a_1x3x3_3d_convolution():
    conv = FrameConv(4, 6, 3, padding=1, stride=2)
    ref = torch.nn.Conv3d(4, 6, (1, 3, 3), padding=(0, 1, 1), stride=(1, 2, 2))
    with torch.no_grad():
        ref.weight.copy_(conv.weight[:, :, None])
        ref.bias.copy_(conv.bias)
    x = torch.randn(2, 4, 3, 8, 8)
    assert torch.allclose(conv(x), ref(x), atol=1e-5)


def test_film_conditioning_changes_the_output_through_scale_and_shift():
    torch.manual_seed(0)
    net = UNet3D(3, 3, UNetConfig(channels=8, channel_mult=(1, 2), heads=2, emb_dim=16, groups=4, scale_shift=True),
                 temporal=False)
    torch.nn.init.normal_(net.out.weight)
    x = torch.randn(2, 3, 1, 8, 8)
    a, b = net(x, torch.zeros(2, 16)), net(x, torch.ones(2, 16))
    assert not torch.allclose(a, b)
    assert all(block.emb.out_features == 2 * block.conv1.out_channels for stage in net.down for block in stage)


def test_field_codec_encodes_padding_frames_of_examples_as_no_pose(windows):
    frames = windows[:2, :2].copy()
    frames[:, 0] = 0  # an example trajectory's front padding
    planes = get_codec("field").encode_target(frames)
    assert torch.all(planes[:, :4, 0] == 0) and torch.equal(planes[:, :, 1], get_codec("field").encode_target(
        windows[:2, 1:2])[:, :, 0])


def test_field_offsets_are_in_the_same_units_on_every_grid(windows):
    """A one-cell offset is 1/8 in the maze as on 8x8: the maze's cells are as far apart against the noise,
    and 8x8 weights warm-started there read offsets at the scale they learned."""
    from ucap.core.grid import AGENT
    codec = get_codec("field")
    frame = windows[:1, 1:2]
    target = codec.encode_target(frame)[0, :, 0]
    ax, ay = np.argwhere(frame[0, 0, ..., 0] == AGENT)[0]
    x = ax + 1 if ax + 1 < frame.shape[2] else ax - 1
    assert target[0, x, ay].item() == pytest.approx((ax - x) / 8)
    assert target[0, ax, ay].item() == 0.0


def test_planners_saved_with_the_grid_scaled_field_refuse_to_load_in_the_maze():
    from ucap.models.planner.model import PLANNER_PRESETS, PlannerConfig
    saved = PlannerConfig(grid=(19, 19), unet=PLANNER_PRESETS["tiny"].unet, codec="field").to_dict()
    assert PlannerConfig.from_dict(saved).field_scale == 8.0
    del saved["field_scale"]  # a run from before the fixed scale
    with pytest.raises(UcapError, match="train it again"):
        PlannerConfig.from_dict(saved)
    eight = PlannerConfig(grid=(8, 8), unet=PLANNER_PRESETS["tiny"].unet, codec="field").to_dict()
    del eight["field_scale"]  # on 8x8 the two scales are the same: old runs load unchanged
    assert PlannerConfig.from_dict(eight).field_scale == 8.0


@pytest.mark.parametrize("grid", [(8, 8), (19, 19)])
def test_the_planners_goal_map_peaks_at_the_same_value_on_every_grid(grid):
    from ucap.models.grounding import PLANNER_HEAT_PEAK, heat_plane
    sure = torch.full((1, *grid), -1e9)
    sure[0, 2, 3] = 0.0
    assert heat_plane(sure, PLANNER_HEAT_PEAK)[0, 0, 2, 3].item() == pytest.approx(16.0)
    assert heat_plane(sure)[0, 0, 2, 3].item() == pytest.approx(grid[0] * grid[1] / 4)  # the IL policies' scale



def _decoded_one_frame_at_a_time(codec, x, current):
    """The field codec's decoding as it was written first, one frame at a time (the batched one must agree)."""
    from ucap.models.planner.codec import FIELD_SCALE, _frame_with, _layout_of

    x = x.float().numpy()
    width, height = x.shape[-2:]
    xs, ys = (c.numpy() for c in codec._coords((width, height)))
    out = np.empty((x.shape[0], x.shape[2], *current.shape[1:]), dtype=np.uint8)
    for i in range(x.shape[0]):
        base, doors, start = _layout_of(current[i])
        for k in range(x.shape[2]):
            f = x[i, :, k]
            ax, ay = (xs + f[0] * FIELD_SCALE).mean(), (ys + f[1] * FIELD_SCALE).mean()
            d = int(np.round(np.arctan2(f[3].mean(), f[2].mean()) / (np.pi / 2))) % 4

            def nearest(standable, ax=ax, ay=ay, d=d):
                dist = np.where(standable, (xs - ax) ** 2 + (ys - ay) ** 2, np.inf)
                px, py = np.unravel_index(np.argmin(dist), dist.shape)
                return px, py, d
            out[i, k] = _frame_with(base, doors, f[4] > 0, start, nearest)
    return out


@pytest.mark.parametrize("level", ["goto-distractor", "goto-distractor-large"])
def test_the_field_codec_decodes_a_batch_as_it_decodes_each_frame(level):
    from ucap.models.planner.codec import FieldCodec
    from ucap.world.envs import make_env

    codec, env = FieldCodec(), make_env(level, "standard")
    current = np.stack([env.reset(seed=s)[0]["image"] for s in range(24)])
    for scale in (0.1, 1.0, 3.0):  # from nearly the truth to mostly noise
        noise = torch.randn(24, 5, 3, *current.shape[1:3], generator=torch.Generator().manual_seed(int(scale * 10)))
        x = codec.encode_target(np.repeat(current[:, None], 3, 1)) + scale * noise
        assert np.array_equal(codec.decode(x, current), _decoded_one_frame_at_a_time(codec, x, current))
