"""MediaPipe models the mediapipe wheel does not bundle, installed from a package registry.

mediapipe 0.10.21's wheel ships Pose's full landmark model only (``model_complexity=1``); for its lite model
(``0``) the legacy ``solutions`` API would fetch ``pose_landmark_lite.tflite`` from Google's storage at first
use, which an offline or firewalled machine cannot. The same model files are published on the npm registry
in MediaPipe's own ``@mediapipe/pose`` package (Apache-2.0): its full model is byte for byte the wheel's,
so its lite model is the one the wheel's graph expects. :func:`fetch` downloads that package once, checks the
model's SHA-256 and writes it (atomically) where mediapipe looks for it, inside the installed ``mediapipe``
package, as mediapipe's own download would. ``dextele fetch-models`` runs it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import os
import tarfile
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import click

from dextele.errors import DexTeleError, InputError, MissingExtraError
from dextele.io import atomic_write_bytes
from dextele.progress import progress_bar, quiet_option


@dataclass(frozen=True)
class ModelFile:
    """A model file of the ``mediapipe`` package that its wheel leaves out.

    Attributes:
        path: Where mediapipe looks for it, relative to the installed ``mediapipe`` package.
        package: The npm package that publishes it.
        version: That package's version.
        member: The file inside the package's tarball.
        sha256: The file's SHA-256 (checked before it is written).
    """

    path: str
    package: str
    version: str
    member: str
    sha256: str

    def tarball_url(self, registry: str) -> str:
        """The package tarball's address on an npm registry (``{registry}/{package}/-/{name}-{version}.tgz``)."""
        name = self.package.rsplit("/", 1)[-1]
        return f"{registry.rstrip('/')}/{self.package}/-/{name}-{self.version}.tgz"


POSE_MODELS = {
    0: ModelFile(path="modules/pose_landmark/pose_landmark_lite.tflite", package="@mediapipe/pose",
                 version="0.5.1675469404", member="package/pose_landmark_lite.tflite",
                 sha256="f17bfbecadb61c3be1baa8b8d851cc6619c870a87167b32848ad20db306b9d61"),
}
"""The pose landmark models by ``model_complexity`` that must be installed (1, the full model, is bundled)."""

DEFAULT_REGISTRY = "https://registry.npmjs.org"
"""The npm registry :func:`fetch` uses unless ``DEXTELE_NPM_REGISTRY`` or npm's ``npm_config_registry`` names
another (a mirror)."""


def registry_url() -> str:
    """The npm registry to fetch from: ``DEXTELE_NPM_REGISTRY``, else ``npm_config_registry``, else npm's own."""
    return os.environ.get("DEXTELE_NPM_REGISTRY") or os.environ.get("npm_config_registry") or DEFAULT_REGISTRY


def mediapipe_dir() -> Path:
    """The installed ``mediapipe`` package's folder (without importing it)."""
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or not spec.submodule_search_locations:
        raise MissingExtraError("mediapipe is not installed; install it with: pip install 'dextele[capture]' && "
                                "pip install --no-deps mediapipe==0.10.21")
    return Path(next(iter(spec.submodule_search_locations)))


def model_path(model: ModelFile) -> Path:
    """Where ``model`` is installed (or would be)."""
    return mediapipe_dir() / model.path


def require_pose_model(complexity: int) -> None:
    """Check that Pose's landmark model of ``model_complexity`` ``complexity`` is installed.

    Raises:
        InputError: ``complexity`` is not 0 or 1.
        MissingExtraError: the lite model (0) is not installed; the message names the command that installs it.
    """
    if complexity not in (0, 1):
        raise InputError(f"pose_complexity: {complexity!r}; expected 0 (lite) or 1 (full)")
    model = POSE_MODELS.get(complexity)
    if model is not None and not model_path(model).is_file():
        raise MissingExtraError(f"MediaPipe's lite pose model is not installed ({model_path(model)}); install it "
                                f"with: dextele fetch-models")


def fetch(models=None, registry: str | None = None, force: bool = False) -> list[Path]:
    """Install ``models`` [:class:`ModelFile`] (default: every model of :data:`POSE_MODELS`) into the mediapipe
    package.

    A model already installed with the right checksum is left alone (unless ``force``). Each package tarball
    is downloaded from ``registry`` (default :func:`registry_url`) into memory, the model read out of it and
    checked against its SHA-256, then written atomically (:func:`dextele.io.atomic_write_bytes`).

    Returns:
        The models' paths.

    Raises:
        DexTeleError: the download failed, or the file in the tarball is not the expected one.
    """
    registry = registry or registry_url()
    out = []
    for model in POSE_MODELS.values() if models is None else models:
        dest = model_path(model)
        if not force and dest.is_file() and _sha256(dest.read_bytes()) == model.sha256:
            out.append(dest)
            continue
        url = model.tarball_url(registry)
        try:
            blob = _download(url)
        except OSError as exc:
            raise DexTeleError(f"fetch-models: {url}: {exc}; expected the {model.package} {model.version} "
                               f"package (set DEXTELE_NPM_REGISTRY to a reachable npm registry)") from None
        try:
            with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
                data = tar.extractfile(model.member).read()
        except (tarfile.TarError, KeyError, AttributeError, OSError) as exc:
            raise DexTeleError(f"fetch-models: {url}: {model.member} cannot be read from the tarball ({exc})") from None
        digest = _sha256(data)
        if digest != model.sha256:
            raise DexTeleError(f"fetch-models: {url}: {model.member} has SHA-256 {digest}; expected {model.sha256}")
        atomic_write_bytes(dest, data)
        out.append(dest)
    return out


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _download(url: str) -> bytes:
    """The body at ``url``, with a progress bar of the bytes (on a terminal)."""
    with urllib.request.urlopen(url, timeout=60) as response:
        total = response.headers.get("Content-Length")
        chunks = []
        with progress_bar(int(total) if total else None, "fetch " + url.rsplit("/", 1)[-1], unit="B") as bar:
            while chunk := response.read(1 << 16):
                chunks.append(chunk)
                bar.update(len(chunk))
        return b"".join(chunks)


@click.command("fetch-models")
@quiet_option
@click.option("--registry", default=None, help=f"npm registry (default: DEXTELE_NPM_REGISTRY, npm_config_registry "
                                               f"or {DEFAULT_REGISTRY}).")
@click.option("--force", is_flag=True, help="Download again even where the model is installed.")
def fetch_models_cmd(registry, force):
    """Install the MediaPipe models its wheel leaves out (the lite pose model: pose_complexity=0)."""
    for path in fetch(registry=registry, force=force):
        click.echo(f"installed {path}")
