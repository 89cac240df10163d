import cv2
import numpy as np
import pytest

from dance.flow import FlowError, get_backend


def _textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Smooth random texture: blurred noise has gradients everywhere, so flow is well-posed."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (h, w)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 2.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min()) * 255
    return np.repeat(tex.astype(np.uint8)[..., None], 3, axis=2)


@pytest.mark.parametrize("dx,dy", [(3, 0), (0, -2), (2, 1)])
def test_dis_recovers_known_integer_shift(dx, dy):
    big = _textured(160, 160)
    a = big[20:140, 20:140]
    # Content moves by (+dx, +dy) from a to b, so b(x) = a(x - d).
    b = big[20 - dy : 140 - dy, 20 - dx : 140 - dx]
    flow = get_backend("dis", preset="medium").estimate(a[None], b[None])
    assert flow.shape == (1, 2, 120, 120) and flow.dtype == np.float32
    inner = flow[0, :, 16:-16, 16:-16]
    assert abs(np.median(inner[0]) - dx) < 0.5
    assert abs(np.median(inner[1]) - dy) < 0.5
    assert np.mean(np.abs(inner[0] - dx) < 0.5) > 0.9


def test_identical_frames_give_near_zero_flow():
    a = _textured(96, 128, seed=3)
    flow = get_backend("dis").estimate(np.stack([a, a]), np.stack([a, a]))
    assert flow.shape == (2, 2, 96, 128)
    assert np.abs(flow).max() < 0.05


def test_bad_input_and_unknown_names():
    dis = get_backend("dis", preset="ultrafast")
    with pytest.raises(FlowError, match="uint8"):
        dis.estimate(np.zeros((1, 8, 8, 3), np.float32), np.zeros((1, 8, 8, 3), np.float32))
    with pytest.raises(FlowError, match="differ"):
        dis.estimate(np.zeros((1, 8, 8, 3), np.uint8), np.zeros((2, 8, 8, 3), np.uint8))
    with pytest.raises(FlowError, match="preset"):
        get_backend("dis", preset="slowest")
    with pytest.raises(FlowError, match="unknown flow backend"):
        get_backend("farneback")


def test_dis_recovers_a_subpixel_shift():
    import cv2

    a = _textured(128, 128, seed=5)
    dx, dy = 1.5, -0.75
    # b(x) = a(x - d): warpAffine maps output x to input x - d with this inverse map.
    shift = np.float32([[1, 0, dx], [0, 1, dy]])
    b = cv2.warpAffine(a, shift, (128, 128), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    flow = get_backend("dis", preset="medium").estimate(a[None], b[None])[0, :, 16:-16, 16:-16]
    assert abs(np.median(flow[0]) - dx) < 0.5 and abs(np.median(flow[1]) - dy) < 0.5
    assert np.mean(np.hypot(flow[0] - dx, flow[1] - dy) < 0.5) > 0.9


def test_finest_scale_zero_follows_a_thin_bar_more_closely():
    import cv2

    background = (_textured(128, 128, seed=9)[..., 0] * 0.5 + 60).astype(np.uint8)

    def bar_at(x):
        frame = background.copy()
        cv2.line(frame, (x * 16, 20 * 16), (x * 16, 100 * 16), 250, 3, cv2.LINE_AA, 4)
        return np.repeat(frame[..., None], 3, axis=2)

    a, b = bar_at(60)[None], bar_at(62)[None]  # a 3 px bar moving 2 px right
    error = {}
    for scale in (None, 0):
        backend = get_backend("dis", preset="medium", finest_scale=scale)
        error[scale] = abs(np.median(backend.estimate(a, b)[0, 0, 30:90, 61]) - 2.0)
    assert error[0] < 0.05 and error[0] < error[None]
    with pytest.raises(FlowError, match="finest_scale"):
        get_backend("dis", finest_scale=7)


def test_flow_does_not_depend_on_the_sizes_seen_before():
    rng = np.random.default_rng(20)
    a = rng.integers(0, 256, (2, 88, 72, 3), dtype=np.uint8)
    b = np.roll(a, 3, axis=2)
    fresh = get_backend("dis").estimate(a, b)
    used = get_backend("dis")
    small = rng.integers(0, 256, (1, 32, 32, 3), dtype=np.uint8)
    used.estimate(small, np.roll(small, 3, axis=2))  # a smaller size first
    np.testing.assert_array_equal(used.estimate(a, b), fresh)


def _runs_in_a_child(height: int, width: int, preset: str, finest_scale: int | None) -> str:
    """'ok', 'error' (cv2.error), 'nan' or 'crash' (killed by a signal) for one raw DIS call."""
    import os

    import cv2

    from dance.flow.dis import PRESETS

    pid = os.fork()
    if pid == 0:
        import faulthandler

        faulthandler.disable()  # pytest's would print the expected segfaults
        os.close(2)
        try:
            dis = cv2.DISOpticalFlow_create(PRESETS[preset])
            if finest_scale is not None:
                dis.setFinestScale(finest_scale)
            a = np.random.default_rng(0).integers(0, 256, (height, width), dtype=np.uint8)
            flow = dis.calc(a, np.roll(a, 1, axis=1), None)
            os._exit(0 if np.isfinite(flow).all() else 3)
        except cv2.error:
            os._exit(2)
        except BaseException:
            os._exit(4)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        return "crash"
    return {0: "ok", 2: "error", 3: "nan"}.get(os.WEXITSTATUS(status), "other")


@pytest.mark.parametrize("preset,finest_scale", [("medium", None), ("ultrafast", None), ("medium", 4)])
def test_the_size_rule_accepts_exactly_the_sizes_dis_runs_on(preset, finest_scale):
    """Each size in its own forked process, since the unsafe ones segfault OpenCV."""
    backend = get_backend("dis", preset=preset, finest_scale=finest_scale)
    sizes = [(h, w) for h in (7, 8, 11, 12, 15, 16, 23, 24, 31, 32) for w in (8, 12, 16, 39, 40, 64, 80, 160, 400)]
    sizes += [(w, h) for h, w in sizes]
    outcomes = {}
    for height, width in sizes:
        try:
            backend.check_size(height, width)
            accepted = True
        except FlowError:
            accepted = False
        outcomes[(height, width)] = (accepted, _runs_in_a_child(height, width, preset, finest_scale))
    wrong = {size: result for size, (accepted, result) in outcomes.items() if accepted != (result == "ok")}
    assert not wrong, wrong
    assert any(result == "crash" for _, result in outcomes.values())  # the grid does reach the crashing sizes


def test_estimate_refuses_a_crashing_size_instead_of_crashing():
    frames = np.zeros((1, 8, 64, 3), np.uint8)
    with pytest.raises(FlowError, match=r"frames of 8x64 \(H x W\) are not supported by DIS \(preset medium\): frames 64 px wide need at least 16 px of height"):
        get_backend("dis").estimate(frames, frames)


def test_pairs_on_several_threads_give_the_same_flows_as_on_one():
    """threads=3 splits a call's pairs over 3 DIS objects on 3 threads; each pair's flow must be the
    one the single-threaded backend gives, bit for bit, across sizes and uneven splits."""
    rng = np.random.default_rng(5)
    one, three = get_backend("dis"), get_backend("dis", threads=3)
    for n, size in ((7, 48), (1, 64), (8, 64), (5, 48)):
        base = (rng.random((n, size, size, 3)) * 255).astype(np.uint8)
        moved = np.roll(base, (1, 2), axis=(1, 2))
        np.testing.assert_array_equal(three.estimate(base, moved), one.estimate(base, moved))
    with pytest.raises(FlowError, match="threads must be >= 1"):
        get_backend("dis", threads=0)


def test_the_backend_turns_opencvs_own_threads_off_without_changing_a_flow():
    """OpenCV's thread pool costs twice the CPU of one thread on small frames; the backend turns it
    off. The flows must be what DIS gives with OpenCV's pool on (4 threads), bit for bit."""
    rng = np.random.default_rng(9)
    frames = (rng.random((3, 96, 128, 3)) * 255).astype(np.uint8)
    moved = np.roll(frames, (2, -1), axis=(1, 2))
    cv2.setNumThreads(4)
    pooled = np.stack([
        cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        .calc(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), None).transpose(2, 0, 1)
        for a, b in zip(frames, moved)
    ])  # fmt: skip
    backend = get_backend("dis")
    assert cv2.getNumThreads() == 1
    np.testing.assert_array_equal(backend.estimate(frames, moved), pooled)
