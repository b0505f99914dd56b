"""``s3://`` stores for real: s3fs against moto's S3 server on 127.0.0.1.

The server (``moto.server.ThreadedMotoServer``, as s3fs's own tests use it) is started on a
free loopback port for the module and stopped after it. Credentials and the endpoint come
from the environment, as fsspec and botocore read them (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL``): haarvol passes nothing of its own. An encode
to S3 gives the same objects, byte for byte, as the same encode to a folder; every level
streams back; an encode interrupted after some bricks is resumed into the same bytes;
``verify`` checks every chunk; a reader without s3fs is told which extra to install.
"""

from __future__ import annotations

import importlib.util
import logging
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.encoder.journal import JOURNAL
from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.formats import open_volume

s3fs = pytest.importorskip("s3fs", reason="the S3 tests need s3fs (haarvol[dev])")
moto_server = pytest.importorskip("moto.server", reason="the S3 tests need moto[server] (haarvol[dev])")

BUCKET = "haarvol-test"
SOURCE = "phantom:24x40x70"  # int16; in bricks of 32, 1x2x3 = 6 bricks, the last x column 6 wide
OPTIONS = {"levels": 2, "chunk": 16}  # level 1 in chunks of 16, level 2 coarse: about 70 objects


def _load_store_compare():
    """``store_files`` of the distributed-encode tests: every file of a store folder."""
    path = Path(__file__).resolve().parent / "test_dask.py"
    spec = importlib.util.spec_from_file_location("_haarvol_test_dask_s3", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.store_files


store_files = _load_store_compare()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A running S3 server on 127.0.0.1, the environment pointing at it, one bucket; yields
    the s3fs filesystem (fsspec's cached instance, the one haarvol's URLs get)."""
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # a line per request otherwise
    port = free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    with pytest.MonkeyPatch.context() as env:
        for name in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_CONFIG_FILE", "AWS_SHARED_CREDENTIALS_FILE"):
            env.delenv(name, raising=False)
        home = tmp_path_factory.mktemp("aws-home")  # no ~/.aws of the machine's
        env.setenv("AWS_CONFIG_FILE", str(home / "config"))
        env.setenv("AWS_SHARED_CREDENTIALS_FILE", str(home / "credentials"))
        env.setenv("AWS_ACCESS_KEY_ID", "haarvol-test-key")
        env.setenv("AWS_SECRET_ACCESS_KEY", "haarvol-test-secret")
        env.setenv("AWS_DEFAULT_REGION", "us-east-1")
        env.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{port}")
        s3fs.S3FileSystem.clear_instance_cache()
        try:
            fs = s3fs.S3FileSystem()
            fs.mkdir(BUCKET)
            yield fs
        finally:
            s3fs.S3FileSystem.clear_instance_cache()
            server.stop()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The same encode into a folder."""
    path = tmp_path_factory.mktemp("s3-reference") / "ref.zarr"
    haarvol.encode(SOURCE, path, **OPTIONS)
    return path


def object_files(fs, prefix: str) -> dict[str, bytes]:
    """Every object under ``prefix`` (relative key -> bytes), read fresh from the server."""
    fs.invalidate_cache()
    keys = sorted(fs.find(prefix))
    return {key[len(prefix) + 1 :]: fs.cat_file(key) for key in keys}


def assert_same_bytes(fs, prefix: str, folder: Path) -> int:
    remote, local = object_files(fs, prefix), store_files(folder)
    assert sorted(remote) == sorted(local), sorted(set(remote) ^ set(local))[:20]
    differing = [key for key in local if remote[key] != local[key]]
    assert not differing, f"{len(differing)} objects differ, e.g. {differing[:10]}"
    return len(local)


def test_encode_stream_and_verify_on_s3(s3, reference) -> None:
    url = f"s3://{BUCKET}/plain/store.zarr"
    meta = haarvol.encode(SOURCE, url, **OPTIONS)
    assert meta.complete and meta.generation is not None
    count = assert_same_bytes(s3, f"{BUCKET}/plain/store.zarr", reference)
    assert count > 6 * 7  # every brick's chunks

    # stream every level, coarse to fine, as a remote reader does
    store = haarvol.open(url)
    assert store.bytes.local is False
    local = haarvol.open(str(reference))
    results = list(store.refine())
    assert [r.level for r in results] == list(range(meta.levels, -1, -1))
    data = open_volume(SOURCE)[...]
    dec = haarvol.forward(data, meta.levels)
    for result in results:
        np.testing.assert_array_equal(result.data, haarvol.inverse(dec, result.level), err_msg=f"level {result.level}")
    assert results[-1].chunks_read == store.reader.stats.chunks_read > 0
    # a region at level 0 through the lazy level array: fewer chunks than the whole volume
    region = haarvol.open(url)
    np.testing.assert_array_equal(region.level(0)[3:7, 20:30, -3:], local.read(0)[3:7, 20:30, -3:])
    assert 0 < region.reader.stats.chunks_read < store.reader.stats.chunks_read

    report = haarvol.verify(url)
    assert report.status == "ok" and report.chunks_checked == report.chunks_expected > 0, report
    assert report.chunks_missing == 0 and report.identity == "checked"

    # a damaged object is found by verify and refused by a reader
    key = f"{BUCKET}/plain/store.zarr/levels/1/ddd/c/0/1/0"
    good = s3.cat_file(key)
    s3.pipe_file(key, good[:-1] + bytes([good[-1] ^ 1]))
    try:
        damaged = haarvol.verify(url)
        assert damaged.status != "ok" and [p.key for p in damaged.problems] == ["levels/1/ddd/c/0/1/0"], damaged
        with pytest.raises(FormatError, match="levels/1/ddd/c/0/1/0"):
            haarvol.open(url, retries=0).level(0)[:, 32:, :20]
    finally:
        s3.pipe_file(key, good)


class Interrupted(Exception):
    """What stops the encode after some bricks (as a Ctrl-C or a lost worker would)."""


def test_an_interrupted_encode_to_s3_resumes_into_the_same_bytes(s3, reference) -> None:
    url = f"s3://{BUCKET}/resumed/store.zarr"
    prefix = f"{BUCKET}/resumed/store.zarr"
    seen: list[tuple[int, int]] = []

    def stop_after_three(done: int, total: int) -> None:
        seen.append((done, total))
        if done == 3:
            raise Interrupted(f"stopped after {done} of {total} bricks")

    with pytest.raises(Interrupted):
        haarvol.encode(SOURCE, url, progress=stop_after_three, **OPTIONS)
    assert seen[-1] == (3, 6)
    # what is left: an incomplete store whose journal records the finished bricks
    journal = [key for key in object_files(s3, prefix) if key.startswith(f"{JOURNAL}/bricks/")]
    assert len(journal) == 3, journal
    with pytest.raises(FormatError, match="incomplete"):
        haarvol.open(url)
    assert haarvol.verify(url).status == "incomplete"

    resumed: list[tuple[int, int]] = []
    meta = haarvol.encode(SOURCE, url, resume=True, progress=lambda d, t: resumed.append((d, t)), **OPTIONS)
    assert meta.complete and resumed[-1] == (3, 3)  # only the bricks the journal did not have
    assert_same_bytes(s3, prefix, reference)  # journal gone, nothing else left behind
    assert haarvol.verify(url).status == "ok"

    # a second encode over it is refused, and replaces it with overwrite
    with pytest.raises(haarvol.HaarvolError, match="already exists"):
        haarvol.encode(SOURCE, url, **OPTIONS)
    haarvol.encode("phantom:20x24x28", url, levels=1, overwrite=True)
    assert haarvol.open(url).shape == (20, 24, 28)
    assert all(not key.startswith("levels/2/") for key in object_files(s3, prefix))  # the old store's keys went


def test_a_missing_bucket_or_store_is_a_clear_error(s3) -> None:
    with pytest.raises(FormatError, match=r"s3://no-such-bucket/store/zarr.json: missing"):
        haarvol.open("s3://no-such-bucket/store")
    with pytest.raises(FormatError, match=rf"s3://{BUCKET}/nothing-here/zarr.json: missing"):
        haarvol.open(f"s3://{BUCKET}/nothing-here")
    with pytest.raises(InvalidInputError, match="nosuch://bucket/store: not a store location fsspec knows"):
        haarvol.open("nosuch://bucket/store")


def test_without_s3fs_the_message_names_the_extra(tmp_path) -> None:
    """s3fs made unimportable in a fresh interpreter: the library and the command line both
    say what to install, and the encode leaves nothing behind."""
    script = (
        "import sys\n"
        "sys.modules['s3fs'] = None\n"
        "import haarvol\n"
        "from haarvol.errors import MissingDependencyError\n"
        "try:\n"
        "    haarvol.open('s3://bucket/store.zarr')\n"
        "except MissingDependencyError as exc:\n"
        "    print('open:', exc)\n"
        "from haarvol.cli import main\n"
        "print('exit:', main(['encode', 'phantom:16x16x16', 's3://bucket/new.zarr', '--levels', '1']))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    opened = next(line for line in lines if line.startswith("open:"))
    assert "s3://bucket/store.zarr" in opened and "s3fs" in opened and "pip install haarvol[s3]" in opened
    assert next(line for line in lines if line.startswith("exit:")) != "exit: 0"
    assert "pip install haarvol[s3]" in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert not list(tmp_path.iterdir())
