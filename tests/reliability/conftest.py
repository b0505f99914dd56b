"""Shared by the reliability tests: real stores of the noisy CT phantom; the fuzz worker
process and its seeds (test_fuzz_random.py, and the corpus replay of test_fuzz.py)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.volume.phantom import shepp_logan


@pytest.fixture(scope="module")
def phantom_store(tmp_path_factory) -> Callable[..., tuple[Path, np.ndarray]]:
    """``make(shape, levels, chunk)``: a store encoded from the phantom, and the phantom."""

    def make(shape: tuple[int, int, int], levels: int, chunk: int) -> tuple[Path, np.ndarray]:
        tmp = tmp_path_factory.mktemp("phantom")
        data = shepp_logan(shape, noise_hu=10.0)
        np.save(tmp / "ct.npy", data)
        haarvol.encode(tmp / "ct.npy", tmp / "ct.zarr", levels=levels, chunk=chunk)
        return tmp / "ct.zarr", data

    return make


# --- the fuzz worker (tests/reliability/fuzz_worker.py) --------------------------------------

WORKER_SCRIPT = Path(__file__).resolve().parent / "fuzz_worker.py"
WORKER_TARGETS = ("nifti", "nifti-gz", "tiff", "dicom", "vol-file", "root", "array", "manifest")


class FuzzWorker:
    """A fuzz_worker.py process: :meth:`run` gives one input's ``(outcome, detail, peak
    RSS bytes)``; an input it does not answer within ``timeout`` s is ``"hang"``, one it
    dies of is ``"died"``; either way a fresh worker takes over."""

    targets = WORKER_TARGETS

    def __init__(self, folder: Path, warm: list[tuple[str, bytes]]) -> None:
        self.folder, self.warm = folder, warm
        self.started = 0
        self.limit = 0  # the worker's RLIMIT_AS, bytes
        self._start()

    def _start(self) -> None:
        import subprocess
        import sys

        self.started += 1
        self.log = (self.folder / f"worker-{self.started}.log").open("w+b")
        self.process = subprocess.Popen([sys.executable, str(WORKER_SCRIPT), str(self.folder)],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log)
        self._send(self.warm)
        answer = self._receive(300)
        assert answer is not None and answer[0] == "ready", f"the fuzz worker did not start: {self._log()}"
        self.limit = int(answer[1])

    def _send(self, value: object) -> None:
        import pickle
        import struct

        body = pickle.dumps(value)
        assert self.process.stdin is not None
        self.process.stdin.write(struct.pack("<I", len(body)) + body)
        self.process.stdin.flush()

    def _receive(self, timeout: float) -> tuple | None:
        """The next frame, or None if none came within ``timeout`` s or the worker died."""
        import pickle
        import select
        import struct

        stream = self.process.stdout
        assert stream is not None
        ready, _, _ = select.select([stream], [], [], timeout)
        if not ready:
            return None
        head = stream.read(4)
        if len(head) < 4:
            return None
        return pickle.loads(stream.read(struct.unpack("<I", head)[0]))

    def _log(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read().decode(errors="replace")[-4000:]

    def run(self, target: str, raw: bytes, timeout: float = 10.0) -> tuple[str, str, int]:
        try:
            self._send((target, raw))
        except BrokenPipeError:
            pass
        answer = self._receive(timeout)
        if answer is not None:
            return answer
        alive = self.process.poll() is None
        self.close()
        outcome = ("hang", f"no answer within {timeout:g} s", 0) if alive else \
            ("died", f"exit status {self.process.returncode}: {self._log()}", 0)
        self._start()
        return outcome

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(10)
        for stream in (self.process.stdin, self.process.stdout):
            if stream is not None:
                stream.close()


def _tiny_store(folder: Path) -> Path:
    data = np.random.default_rng(1).integers(0, 4096, (21, 18, 13), dtype=np.uint16)
    np.save(folder / "tiny.npy", data)
    haarvol.encode(folder / "tiny.npy", folder / "tiny.zarr", levels=2, chunk=8)
    return folder / "tiny.zarr"


@pytest.fixture(scope="session")
def fuzz_seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[bytes]]:
    """Valid inputs per worker target, freshly written by real writers (nibabel, haarvol's
    TIFF and VOL writers, pydicom's test files, a real store), plus the corpus's inputs."""
    import gzip
    import json

    import nibabel
    from pydicom.data import get_testdata_file

    from haarvol.io.sources.tiff import write_tiff_stack
    from haarvol.io.sources.vol import create_vol

    folder = tmp_path_factory.mktemp("fuzz-seeds")
    rng = np.random.default_rng(7)
    small = rng.integers(0, 1000, (6, 7, 5)).astype(np.int16)
    seeds: dict[str, list[bytes]] = {name: [] for name in WORKER_TARGETS}
    for i, (array, slope) in enumerate([(small, None), (small.astype(np.float32) / 7, None), (small, 2.5)]):
        image = nibabel.Nifti1Image(array.transpose(2, 1, 0), np.diag([0.9, 1.1, 1.3, 1.0]))
        if slope is not None:
            image.header.set_slope_inter(slope, -3.0)
        nibabel.save(image, folder / f"s{i}.nii")
        raw = (folder / f"s{i}.nii").read_bytes()
        seeds["nifti"].append(raw)
        seeds["nifti-gz"].append(gzip.compress(raw))
    for compression in ("zip", "none"):
        write_tiff_stack(folder / f"s-{compression}.tif", small.astype(np.uint16), compression=compression)
        seeds["tiff"].append((folder / f"s-{compression}.tif").read_bytes())
    seeds["dicom"] += [Path(get_testdata_file(name)).read_bytes()
                       for name in ("CT_small.dcm", "MR_small.dcm", "image_dfl.dcm", "MR_small_RLE.dcm")]
    for suffix, data in [(".vols", small.astype(np.uint8)), (".volb", np.stack([small.astype(np.uint8)] * 4, -1))]:
        with create_vol(folder / f"s{suffix}", data.shape) as writer:
            writer.write_box((0, 0, 0), data)
        seeds["vol-file"].append((folder / f"s{suffix}").read_bytes())
    store = _tiny_store(folder)
    sealed = (store / "zarr.json").read_bytes()
    document = json.loads(sealed)
    for name in ("root_checksum", "generation", "manifests"):
        document["attributes"]["haarvol"].pop(name)
    seeds["root"] += [sealed, json.dumps(document, indent=2).encode()]
    seeds["array"] += [(store / key).read_bytes() for key in ("approx/zarr.json", "levels/1/ddd/zarr.json")]
    seeds["manifest"] += seeds["array"]
    corpus = Path(__file__).resolve().parent / "corpus"
    for target in WORKER_TARGETS:
        seeds[target] += [p.read_bytes() for p in sorted((corpus / target).glob("*")) if p.is_file()]
    return seeds


@pytest.fixture(scope="session")
def fuzz_worker(tmp_path_factory: pytest.TempPathFactory, fuzz_seeds: dict[str, list[bytes]]
                ) -> Iterator[FuzzWorker]:
    worker = FuzzWorker(tmp_path_factory.mktemp("fuzz-worker"),
                        [(target, seeds[0]) for target, seeds in fuzz_seeds.items()])
    yield worker
    worker.close()
