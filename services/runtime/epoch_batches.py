"""Epoch batches of an unpaced stream (messages/WIRE.md, "Epoch batches").

A source's stream is ``(kind, payload)`` in epoch order: ``truth``, ``ins``,
``gravity`` per raw epoch and each ``sample`` after the epoch that completes it.
Unpaced, :func:`batched` regroups it: the ``i``-th message of a raw kind is that
kind's epoch ``i`` of the run, and its epochs ``j B .. (j + 1) B - 1`` travel as one
``<kind>_batch`` message with sequence number ``j`` (``payload["seq"]``). A kind's
batch goes out when it is full (or at the end of the stream); a sample goes out once
the INS and gravity epochs up to its ``end_t_ns`` have gone, so a sample still
follows the epochs it was formed from. A source resumed mid-run (``counts_before``:
the messages of each kind its predecessor published) starts each kind mid-batch:
that batch's rest gets the batch's number again (a consumer drops, by ``t_ns``,
epochs it already has).

Why: a Python service spends 50-120 us of CPU per message (decode, checks,
bookkeeping); one message per epoch and stream made the source, the recorder and
the evaluator the bottleneck of an unpaced bench.
"""

from __future__ import annotations

import argparse
from typing import Iterable, Iterator

import numpy as np

#: The batch kind of each raw kind.
BATCH_KIND = {"truth": "truth_batch", "ins": "ins_batch", "gravity": "gravity_batch"}
#: The raw kind of each batch kind.
RAW_KIND = {v: k for k, v in BATCH_KIND.items()}
#: Epochs per batch of gravnav's sources when unpaced (one matching interval at 1 Hz and 60 s).
DEFAULT_EPOCH_BATCH = 60
#: The array fields of each raw kind (stacked one row per epoch in its batch).
_ARRAYS = {"truth": ("position", "velocity"), "ins": ("position", "velocity", "covariance"),
           "gravity": ("anomaly_mgal",)}


def add_epoch_batch_arg(parser: argparse.ArgumentParser) -> None:
    """The sources' ``--epoch-batch B`` option (check it with :func:`check_epoch_batch_arg`)."""
    parser.add_argument("--epoch-batch", type=int, default=DEFAULT_EPOCH_BATCH, metavar="B",
                        help=f"unpaced, publish the raw epochs in batches of B (default {DEFAULT_EPOCH_BATCH}; 1 = one "
                             "message per epoch; messages/WIRE.md, Epoch batches)")


def check_epoch_batch_arg(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``parser.error`` naming ``--epoch-batch`` unless it is >= 1."""
    if args.epoch_batch < 1:
        parser.error(f"--epoch-batch: must be >= 1 [epochs], got {args.epoch_batch}")


def batch_payload(kind: str, payloads: list[dict]) -> dict:
    """The ``<kind>_batch`` payload fields of consecutive ``kind`` payloads (``t_ns`` a list)."""
    out: dict = {"t_ns": [int(p["t_ns"]) for p in payloads]}
    for name in _ARRAYS[kind]:
        out[name] = np.array([p[name] for p in payloads], dtype=np.float64)
    return out


def unbatched(kind: str, payload: dict) -> Iterator[tuple[str, dict]]:
    """The raw ``(kind, payload)`` of each epoch of a batch payload (``kind`` a batch kind)."""
    raw = RAW_KIND[kind]
    names = _ARRAYS[raw]
    for i, t in enumerate(payload["t_ns"]):
        yield raw, {"t_ns": int(t), **{n: (float(payload[n][i]) if n == "anomaly_mgal" else payload[n][i])
                                       for n in names}}


def batched(messages: Iterable[tuple[str, dict]], size: int, counts_before: dict | None = None
            ) -> Iterator[tuple[str, dict]]:
    """``messages`` with the raw epochs of each kind in batches of ``size`` (module docstring).

    Parameters
    ----------
    messages : iterable of (str, dict)
        The per-epoch stream (kinds ``truth``, ``ins``, ``gravity``, ``sample``).
    size : int
        Epochs per batch B, >= 1.
    counts_before : dict, optional
        Messages of each kind published before this stream (a resumed source).

    Yields
    ------
    (str, dict)
        ``<kind>_batch`` payloads (with ``seq``, the batch number) and the samples.
    """
    if not isinstance(size, int) or size < 1:
        raise ValueError(f"size must be an int >= 1 [epochs], got {size!r}")
    count = {kind: int((counts_before or {}).get(kind, 0)) for kind in BATCH_KIND}  # epochs of each kind so far
    buffers: dict[str, list[dict]] = {kind: [] for kind in BATCH_KIND}
    gone = {"ins": -1, "gravity": -1}  # t_ns of the last epoch of each kind sent in a batch
    pending: list[dict] = []  # samples waiting for their epochs

    def flush(kind: str) -> Iterator[tuple[str, dict]]:
        buf = buffers[kind]
        if not buf:
            return
        seq = (count[kind] - len(buf)) // size
        yield BATCH_KIND[kind], {**batch_payload(kind, buf), "seq": seq}
        if kind in gone:
            gone[kind] = int(buf[-1]["t_ns"])
        buffers[kind] = []

    def release(everything: bool = False) -> Iterator[tuple[str, dict]]:
        while pending and (everything or pending[0]["end_t_ns"] <= min(gone.values())):
            yield "sample", pending.pop(0)

    for kind, payload in messages:
        if kind == "sample":
            pending.append(payload)
            yield from release()
            continue
        if kind not in BATCH_KIND:
            raise ValueError(f"kind must be one of {sorted(BATCH_KIND)} or 'sample', got {kind!r}")
        buffers[kind].append(payload)
        count[kind] += 1
        if count[kind] % size == 0:
            yield from flush(kind)
            yield from release()
    for kind in BATCH_KIND:
        yield from flush(kind)
    yield from release(everything=True)
