"""The encoders a logged model carries are copies of the installed ones and give identical features."""

import json

import numpy as np
import pytest

from models.deploy.encoders import load_encoders
from models.encoders.frozen import image_encoder, text_encoder
from models.ravla.pyfunc import ENCODERS_FILE, IMAGE_WEIGHTS, MINILM_FILES, TEXT_MODEL, save_encoders


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    folder = tmp_path_factory.mktemp("encoders")
    return folder, save_encoders(folder, image_px=64)


def _frames():
    from assets.generator.scene import scene_for

    scene = scene_for("so101")
    return [scene.render(np.array([0.1, 0.4, -0.5, 0.3, 0.2]), g, {}) for g in (0.0, 1.0)]


def test_the_bundle_holds_the_weights_and_says_what_they_are(bundle):
    folder, desc = bundle
    assert json.loads((folder / ENCODERS_FILE).read_text()) == desc
    assert desc["image"] == {"name": "efficientnet-lite0@64px", "file": IMAGE_WEIGHTS, "image_px": 64, "dim": 1280}
    assert desc["text"]["name"] == "all-minilm-l6-v2" and desc["keypoints"]["name"] == "colour-keypoints-v3"
    files = sorted(str(p.relative_to(folder / TEXT_MODEL)) for p in (folder / TEXT_MODEL).rglob("*") if p.is_file())
    assert files == sorted(MINILM_FILES)  # no README, no training-data list
    with pytest.raises(ValueError, match="multiple of 32"):
        save_encoders(folder / "bad", image_px=50)


def test_bundled_encoders_load_from_the_copies_and_match_the_installed_ones(bundle):
    folder, _ = bundle
    enc = load_encoders(folder)
    assert enc.image.weights_path.parent == folder and enc.text.model_dir == folder / TEXT_MODEL
    assert enc.image_px == 64 and enc.image.name == image_encoder(64).name
    frames = _frames()
    assert np.array_equal(enc.image.encode(frames), image_encoder(64).encode(frames))
    texts = ["pick the red cube", "push the blue cube to the left"]
    assert np.array_equal(enc.text.encode(texts), text_encoder().encode(texts))


def test_a_folder_without_copies_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="carries no encoder copies"):
        load_encoders(tmp_path)
    (tmp_path / ENCODERS_FILE).write_text(
        json.dumps({"image": {"file": "w.pth", "image_px": 96}, "text": {"folder": "t"}})
    )
    with pytest.raises(FileNotFoundError, match="w.pth: named in encoders.json but missing"):
        load_encoders(tmp_path)
