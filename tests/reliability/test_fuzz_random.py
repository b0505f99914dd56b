"""Random fuzzing for a bounded time: inputs of every parser (NIfTI ``.nii`` and
``.nii.gz``, TIFF, DICOM, VOL, the root and array ``zarr.json``, the manifest) are drawn
from valid seeds (conftest.py's ``fuzz_seeds``: freshly written files and the corpus) by
random mutations, bytes or structure (a JSON value replaced, a root re-signed so that its
checksum holds, a manifest's entries changed, a NIfTI header mutated inside its gzip, a
deflated DICOM dataset mutated inside its deflate stream),
and run in a worker process (fuzz_worker.py) whose address space is capped at its warm
size plus 1 GiB and whose every input must be answered within 10 s.

An input passes when it parses (and its volume reads) or ends in a :class:`HaarvolError`;
anything else (another exception, a hang, a death, an allocation past the cap) fails the
test, and the input is saved as ``corpus/TARGET/HASH``, which test_fuzz.py's
``test_corpus_replays`` then replays for ever.

Time: ``HAARVOL_FUZZ_SECONDS`` (tests/run.sh sets 30 per interpreter in CI; 20 when unset,
for local runs). ``HAARVOL_FUZZ_SEED`` replays a run (the seed is printed).
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import json
import math
import os
import random
import struct
import time
import zlib
from collections import Counter
from pathlib import Path
from typing import Any

from haarvol.store.meta import canonical_hash

CORPUS = Path(__file__).resolve().parent / "corpus"
SECONDS = float(os.environ.get("HAARVOL_FUZZ_SECONDS", "20"))
INPUT_TIMEOUT = 10.0  # s: an input not answered by then is a hang
INTERESTING_INTS = [0, 1, -1, 2, 0x7F, 0x80, 0xFF, 0x7FFF, 0x8000, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF,
                    1 << 30, 65536, 2**63 - 1, 2**64 - 1]
INTERESTING_FLOATS = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, 1e30, -1e30, 3.4e38, 1.7e308]
TOKENS = [b"99999999999999999999", b"1e999", b"-1e999", b"NaN", b"Infinity", b"-0", b"null", b"[]", b"{}",
          b'"x"', b"true", b"4294967296", b"-9223372036854775809", b"\x00", b"\xff\xfe", b"[" * 200]
DEFLATED_UID = b"1.2.840.10008.1.2.1.99"
HEADER_BYTES = {"nifti": 352, "nifti-gz": 64, "tiff": 256, "dicom": 2048, "vol-file": 17}
JSON_VALUES: list[Any] = [None, True, False, 0, -1, 1, 2**31, 2**64, -(2**63), 1e308, -1e308, 0.5, "", "x", "<u2",
                          "|u1", "<f8", "<c8", "O", [], {}, [0], [1, 1, 1], [-1, 2, 3], {"name": "x"}, "NaN"]


# --- mutations ------------------------------------------------------------------------------------


def mutate_bytes(rng: random.Random, data: bytes, seeds: list[bytes], header: int, text: bool) -> bytes:
    """1-4 byte-level mutations, mostly within the first ``header`` bytes."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        span = min(len(out), header) if rng.random() < 0.75 else len(out)
        pos = rng.randint(0, span)
        op = rng.choice(["flip", "byte", "int", "float", "truncate", "insert", "delete", "splice", "repeat",
                         "token" if text else "int"])
        if op == "flip" and pos < len(out):
            out[pos] ^= 1 << rng.randrange(8)
        elif op == "byte" and pos < len(out):
            out[pos] = rng.randrange(256)
        elif op == "int":
            width = rng.choice([1, 2, 4, 8])
            value = rng.choice(INTERESTING_INTS) % (1 << (8 * width))
            out[pos:pos + width] = value.to_bytes(width, rng.choice(["little", "big"]))
        elif op == "float":
            form = rng.choice(["<f", ">f", "<d", ">d"])
            value = rng.choice(INTERESTING_FLOATS)
            if "f" in form and math.isfinite(value) and abs(value) > 3.4e38:
                value = math.inf
            out[pos:pos + struct.calcsize(form)] = struct.pack(form, value)
        elif op == "truncate":
            del out[pos:]
        elif op == "insert":
            out[pos:pos] = rng.randbytes(rng.randint(1, 16))
        elif op == "delete":
            del out[pos:pos + rng.randint(1, 64)]
        elif op == "splice":
            other = rng.choice(seeds)
            out[pos:] = other[rng.randint(0, len(other)):]
        elif op == "repeat":
            out[pos:pos] = out[pos:pos + rng.randint(1, 64)] * rng.randint(2, 50)
        elif op == "token":
            out[pos:pos] = rng.choice(TOKENS)
    return bytes(out)


def _paths(node: Any, trail: tuple = ()) -> list[tuple]:
    found = [trail]
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        found += _paths(value, trail + (key,))
    return found


def edit_json(rng: random.Random, document: Any) -> Any:
    """The document with 1-3 values anywhere in it replaced, deleted or duplicated."""
    edited = json.loads(json.dumps(document))
    for _ in range(rng.randint(1, 3)):
        trails = _paths(edited)[1:]
        if not trails:
            break
        trail = rng.choice(trails)
        node = edited
        for key in trail[:-1]:
            node = node[key]
        last = trail[-1]
        choice = rng.random()
        if choice < 0.15 and isinstance(node, dict):
            del node[last]
        elif choice < 0.3 and isinstance(node, list):
            node.insert(last, json.loads(json.dumps(node[last])))
        elif choice < 0.45 and isinstance(node[last], (int, float)) and not isinstance(node[last], bool):
            node[last] = node[last] * rng.choice([-1, 2, 1000, 0.5]) + rng.choice([0, 1, -1])
        else:
            node[last] = json.loads(json.dumps(rng.choice(JSON_VALUES)))  # a copy: the edits go on in it
    return edited


def resign(document: Any) -> Any:
    """A root whose checksum is recomputed after an edit, so that the fields behind it are reached."""
    attributes = document.get("attributes") if isinstance(document, dict) else None
    data = attributes.get("haarvol") if isinstance(attributes, dict) else None
    if isinstance(data, dict) and "root_checksum" in data:
        data["root_checksum"] = canonical_hash({k: v for k, v in data.items() if k != "root_checksum"})
    return document


def mutate(rng: random.Random, target: str, seeds: list[bytes]) -> bytes:
    seed = rng.choice(seeds)
    if target in ("root", "array") and rng.random() < 0.6:
        try:
            document = json.loads(seed)
        except ValueError:  # a corpus input that is not JSON
            return mutate_bytes(rng, seed, seeds, len(seed), True)
        edited = edit_json(rng, document)
        if target == "root" and rng.random() < 0.8:
            edited = resign(edited)
        return json.dumps(edited, allow_nan=True).encode()
    if target == "manifest":
        try:
            document = json.loads(seed)
            entries = base64.b64decode(document["attributes"]["manifest"])
        except (ValueError, KeyError, TypeError):
            return mutate_bytes(rng, seed, seeds, len(seed), True)
        document["attributes"]["manifest"] = base64.b64encode(
            mutate_bytes(rng, entries, [entries], len(entries), False)).decode()
        return json.dumps(document).encode()
    if target == "nifti-gz" and rng.random() < 0.7:
        try:
            inner = gzip.decompress(seed)
        except (OSError, EOFError, zlib.error):
            inner = None
        if inner is not None:
            return gzip.compress(mutate_bytes(rng, inner, [inner], 352, False), 1)
    if target == "dicom" and DEFLATED_UID in seed[:1024] and rng.random() < 0.5:
        inflated = deflated_parts(seed)
        if inflated is not None:  # the dataset mutated inside its deflate stream
            meta, dataset = inflated
            deflate = zlib.compressobj(6, zlib.DEFLATED, -zlib.MAX_WBITS)
            return meta + deflate.compress(mutate_bytes(rng, dataset, [dataset], 2048, False)) + deflate.flush()
    text = target in ("root", "array")
    return mutate_bytes(rng, seed, seeds, HEADER_BYTES.get(target, len(seed)), text)


def deflated_parts(raw: bytes) -> tuple[bytes, bytes] | None:
    """A deflated DICOM file's preamble and file meta, and its inflated dataset."""
    import io

    import pydicom

    handle = io.BytesIO(raw)
    try:
        pydicom.filereader.read_preamble(handle, False)
        pydicom.filereader._read_file_meta_info(handle)
        return raw[:handle.tell()], zlib.decompress(raw[handle.tell():], -zlib.MAX_WBITS)
    except Exception:  # a seed from the corpus that is no longer a deflated file
        return None


# --- the test -------------------------------------------------------------------------------------


def save(target: str, raw: bytes) -> Path:
    """Keep a failing input in the corpus, named by its hash, in its target's folder."""
    folder = CORPUS / target
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / hashlib.sha256(raw).hexdigest()[:16]
    path.write_bytes(raw)
    return path


def test_random_fuzz_for_a_bounded_time(fuzz_seeds: dict[str, list[bytes]], fuzz_worker) -> None:
    seed = int(os.environ.get("HAARVOL_FUZZ_SEED", str(time.time_ns() % 2**32)))
    rng = random.Random(seed)
    targets = sorted(fuzz_seeds)
    counts: Counter = Counter()
    peak = 0
    failures: list[str] = []
    symptoms: set[tuple[str, str, str]] = set()
    deadline = time.monotonic() + SECONDS
    while time.monotonic() < deadline:
        target = rng.choice(targets)
        raw = mutate(rng, target, fuzz_seeds[target])
        outcome, detail, rss = fuzz_worker.run(target, raw, INPUT_TIMEOUT)
        counts[f"{target} {outcome}"] += 1
        peak = max(peak, rss)
        if outcome not in ("ok", "error"):
            # one input per target and symptom (the traceback's last line) goes into the corpus
            symptom = (target, outcome, (detail.strip().splitlines() or [""])[-1])
            if symptom not in symptoms:
                symptoms.add(symptom)
                failures.append(f"{save(target, raw)} ({target}, {outcome}): {detail}")
    total = sum(counts.values())
    print(f"\nrandom fuzz, seed {seed}: {total} inputs in {SECONDS:g} s, worker peak RSS {peak >> 20} MiB "
          f"(address space capped at {fuzz_worker.limit >> 20} MiB), {fuzz_worker.started} worker starts; "
          f"{dict(sorted(counts.items()))}")
    assert total >= len(targets), f"only {total} inputs in {SECONDS:g} s"
    assert not failures, f"seed {seed}: {len(failures)} kinds of failure:\n" + "\n\n".join(failures[:5])
