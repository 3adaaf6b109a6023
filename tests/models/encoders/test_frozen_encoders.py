"""The frozen pretrained encoders, for real: shapes, determinism, batching, what their features separate."""

import numpy as np
import pytest

from models.encoders.frozen import IMAGE_DIM, TEXT_DIM, ImageEncoder, TextEncoder, image_encoder, text_encoder


def _scene(x: int, colour=(220, 40, 40), size=(96, 128), seed=0) -> np.ndarray:
    """A grey noisy table with a coloured block whose left edge is at column ``x``."""
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(120, 6, (*size, 3)), 0, 255).astype(np.uint8)
    img[40:70, x : x + 30] = colour
    return img


@pytest.fixture(scope="module")
def enc() -> ImageEncoder:
    return ImageEncoder(64, batch_size=4)


def test_image_features_have_the_documented_shape_and_name(enc):
    assert enc.name == "efficientnet-lite0@64px" and enc.dim == IMAGE_DIM == 1280
    assert ImageEncoder().name == "efficientnet-lite0@96px"
    frames = [_scene(10), _scene(80, size=(96, 96))]  # both camera shapes in one call
    f = enc.encode(frames)
    assert f.shape == (2, 1280) and f.dtype == np.float32 and np.isfinite(f).all()
    assert enc.encode([]).shape == (0, 1280)
    assert enc.preprocess(frames).shape == (2, 3, 64, 64)


def test_image_features_are_deterministic_and_do_not_depend_on_the_batch(enc):
    frames = [_scene(x, seed=x) for x in range(0, 90, 10)]  # 9 frames: batches of 4, 4, 1
    a, b = enc.encode(frames), enc.encode(frames)
    assert np.array_equal(a, b)
    one = np.concatenate([enc.encode([f]) for f in frames])
    np.testing.assert_allclose(one, a, rtol=1e-4, atol=1e-4)


def test_image_features_separate_scenes_more_than_sensor_noise(enc):
    def cos(u, v):
        return float(u @ v / np.linalg.norm(u) / np.linalg.norm(v))

    base, noisy, moved, other = enc.encode(
        [_scene(10), _scene(10, seed=1), _scene(90), _scene(10, colour=(40, 40, 220))]
    )
    assert cos(base, noisy) > 0.97  # measured 0.984
    assert cos(base, noisy) > cos(base, moved) + 0.01  # 0.961: where the block is
    assert cos(base, noisy) > cos(base, other) + 0.1  # 0.748: what colour it is


def test_the_input_scaling_is_the_models_own(enc):
    x = enc.preprocess([np.full((96, 128, 3), 255, np.uint8), np.zeros((32, 32, 3), np.uint8)])
    np.testing.assert_allclose(x[0], 128 / 128)
    np.testing.assert_allclose(x[1], -127 / 128)


def test_bad_frames_and_settings_are_refused(enc):
    with pytest.raises(ValueError, match=r"frame 1 must be HxWx3 uint8 RGB, got shape \(96, 128\)"):
        enc.encode([_scene(0), np.zeros((96, 128), np.uint8)])
    with pytest.raises(ValueError, match="dtype float32"):
        enc.encode([_scene(0).astype(np.float32)])
    with pytest.raises(ValueError, match=r"multiple of 32 \(>= 32\), got 100"):
        ImageEncoder(100)


def test_encoders_load_lazily_and_once_per_process():
    e = ImageEncoder(128)
    assert e._model is None  # nothing loaded until the first encode
    assert image_encoder(128) is image_encoder(128) and image_encoder(128) is not image_encoder(64)
    assert text_encoder() is text_encoder()
    assert TextEncoder()._model is None


@pytest.mark.slow
def test_text_features_are_unit_norm_deterministic_and_semantic():
    t = TextEncoder(batch_size=2)
    assert t.name == "all-minilm-l6-v2" and t.dim == TEXT_DIM == 384
    texts = ["push the red block to the left", "slide the red cube leftwards", "open the drawer", "pour the water"]
    a = t.encode(texts)
    assert a.shape == (4, 384) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(t.encode(texts[:1]), a[:1], atol=1e-5)
    sim = a @ a.T
    assert sim[0, 1] > sim[0, 2] + 0.2 and sim[0, 1] > sim[0, 3] + 0.2
    assert t.encode([]).shape == (0, 384)
    with pytest.raises(TypeError, match="text 0 must be a str"):
        t.encode([3])
