"""The frozen encoders of a logged policy model, built from the copies its folder carries.

``models.ravla.pyfunc.save_encoders`` copies the EfficientNet-Lite0 weight file and the MiniLM
sentence-transformers files into the model; here they are loaded from those copies, never from the
installed wheels or a hub, so a served model needs nothing but its folder. The encoders subclass the
training ones (``models.encoders.frozen``) and change only where the weights come from: the
preprocessing and the forward pass are the same code, so the features are the training features.
"""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

from models.encoders.frozen import ImageEncoder, TextEncoder
from models.encoders.scene import ColourKeypoints
from models.ravla.pyfunc import ENCODERS_FILE


class BundledImageEncoder(ImageEncoder):
    """``ImageEncoder`` whose EfficientNet-Lite0 weights are read from ``weights_path``."""

    def __init__(self, weights_path: Path, image_px: int, batch_size: int = 64):
        super().__init__(image_px, batch_size)
        self.weights_path = Path(weights_path)

    def _load(self):
        if self._model is None:
            from efficientnet_lite_pytorch import EfficientNet

            with contextlib.redirect_stdout(io.StringIO()):  # it prints "Loaded pretrained weights ..."
                model = EfficientNet.from_pretrained(
                    "efficientnet-lite0", weights_path=str(self.weights_path), image_size=self.image_px
                )
            self._model = model.eval()
        return self._model


class BundledTextEncoder(TextEncoder):
    """``TextEncoder`` whose MiniLM sentence-transformers folder is ``model_dir``."""

    def __init__(self, model_dir: Path, batch_size: int = 64):
        super().__init__(batch_size)
        self.model_dir = Path(model_dir)

    def _load(self):
        if self._model is None:
            from sentence_transformers import SentenceTransformer

            self._model = SentenceTransformer(str(self.model_dir), device="cpu").eval()
        return self._model


@dataclass
class Encoders:
    """The three frame / text encoders a prediction runs, as one folder's copies describe them."""

    image: BundledImageEncoder
    text: BundledTextEncoder
    keypoints: ColourKeypoints

    @property
    def image_px(self) -> int:
        return self.image.image_px

    def warm_up(self) -> None:
        """Load the weights now (a server's first request should not pay for it)."""
        self.image._load()
        self.text._load()


def load_encoders(folder: Path) -> Encoders:
    """The encoders of a folder ``save_encoders`` wrote (``ENCODERS_FILE`` and the copies it names).

    Raises:
        FileNotFoundError: the folder has no ``ENCODERS_FILE`` or a copy it names is missing.
    """
    folder = Path(folder)
    path = folder / ENCODERS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; this model folder carries no encoder copies")
    desc = json.loads(path.read_text())
    weights, text_dir = folder / desc["image"]["file"], folder / desc["text"]["folder"]
    for p in (weights, text_dir):
        if not p.exists():
            raise FileNotFoundError(f"{p}: named in {ENCODERS_FILE} but missing")
    return Encoders(
        BundledImageEncoder(weights, int(desc["image"]["image_px"])),
        BundledTextEncoder(text_dir),
        ColourKeypoints(),
    )
