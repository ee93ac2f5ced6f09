"""Recorder, MCAP tools and replayer (services/recorder.py, mcap_io.py, mcap_tools.py, replayer.py).

A router runs in-process on a free loopback port (multicast scouting off); the
recorder and the replayer run as subprocesses in client mode connected to it.
One recording, made once for the module, feeds the file, recovery and replay
tests. Every wait is bounded.
"""

from __future__ import annotations

import logging
import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader

from messages import keys
from messages.codec import decode, encode
from messages.schema import SCHEMA_DIR
from messages.sequence import Stamper
from messages.examples import EXAMPLES
from messages.types import SCHEMA_VERSION, Control, Fix, GravitySample, InsSolution, RunInfo, Sample, ServiceStatus, Truth
from services.runtime.liveliness import wait_for_liveliness
from services.runtime.service import ServiceRuntime
from services.runtime.zenoh_config import zenoh_config
from services.files.mcap_format import McapSessionError
from services.files.mcap_reader import iter_session, summarize
from services.files.mcap_writer import McapSessionWriter
from services.files.mcap_tools import info_text, recover
from services.runtime.run_context import fetch_run_info
from services.runtime.stream_source import payload_fields, publish_stream

ROOT = Path(__file__).resolve().parents[1]
RUN = "rec-test"
NEW_RUN = "rec-replay"
EPOCHS = 100
SIM = "sim-test"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout_s: float, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", module, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc: subprocess.Popen, timeout_s: float = 10.0) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"{proc.args[2]} did not exit within {timeout_s} s:\n{err[-3000:]}")
    return proc.returncode, err


class Sink:
    """Thread-safe list of (key, message) from a raw subscriber, in arrival order."""

    def __init__(self):
        self.items: list[tuple[str, object]] = []
        self._lock = threading.Lock()

    def __call__(self, data: bytes, key: str) -> None:
        msg = decode(data)
        with self._lock:
            self.items.append((key, msg))

    def of(self, kind: str) -> list:
        with self._lock:
            return [m for _, m in self.items if m.KIND == kind]


def epoch_payloads(i: int) -> tuple[dict, dict, dict]:
    """Payload fields of epoch ``i``; a few values exercise exact float transport."""
    t_ns = 1_000_000_000 * i
    special = [2.2250738585072014e-308, -0.0, 5e-324, 1e308][i % 4] if i % 10 == 3 else 0.1 * i  # NaN: gravity only
    truth = {"t_ns": t_ns, "position": [100.0 + 1.1 * i, -50.0 + 0.3 * i], "velocity": [1.5, 0.25 * math.sin(i)]}
    ins = {
        "t_ns": t_ns,
        "position": [100.0 + 1.1 * i + 1 / 3, -50.0 + 0.3 * i - 1 / 7],
        "velocity": [1.5 + 1e-9 * i, special],
        "covariance": [[100.0 + i, 2.5], [2.5, 64.0 + i / 3]],
    }
    gravity = {"t_ns": t_ns, "anomaly_mgal": math.nan if i == 7 else -12.375 + math.pi * i}
    return truth, ins, gravity


def sample_payload(k: int, end_t_ns: int) -> dict:
    """Payload fields of a matching sample ``k`` completed at ``end_t_ns`` (the golden sample's values)."""
    return {**payload_fields(EXAMPLES["sample"]), "k": k, "t_ns": end_t_ns - 5_000_000_000, "end_t_ns": end_t_ns}


def run_info_message(stamper: Stamper) -> RunInfo:
    return stamper.make(RunInfo, **{**payload_fields(EXAMPLES["run_info"]), "scenario": "synthetic-test",
                                    "config_json": '{"seed": 20240501}', "matchers": ("pf", "tercom")})


def field_bits(value):
    """A value reduced to comparable bits: arrays and floats by their bytes."""
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, float):
        return struct.pack("<d", value)
    return value


def payload_bits(msg) -> dict:
    return {k: field_bits(v) for k, v in payload_fields(msg).items()}


# ------------------------------------------------------------------ the module's bus and recording
@pytest.fixture(scope="module")
def router():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ServiceRuntime("router", config=zenoh_config("router", listen=[ep]), handle_signals=False):
        yield ep


def client(ep: str, name: str, run: str) -> ServiceRuntime:
    return ServiceRuntime(name, config=zenoh_config("client", connect=[ep]), run_id=run, handle_signals=False)


@pytest.fixture(scope="module")
def recording(router, tmp_path_factory):
    """Record a synthetic run (plus one malformed payload) through a recorder subprocess."""
    out = tmp_path_factory.mktemp("rec") / "session.mcap"
    t0 = time.perf_counter()
    proc = spawn("services.recorder", "--run", RUN, "--out", str(out), "--chunk-size", "4096", "--mode", "client", "--connect", router)
    sent: list[tuple[str, bytes]] = []
    try:
        with client(router, "tester", RUN) as rt:
            assert wait_for_liveliness(rt, ["recorder"], 10.0), "recorder never announced"
            statuses = Sink()
            rt.subscribe(keys.status(RUN, "recorder"), statuses, raw=True)
            pubs = {
                k: rt.publisher(k)
                for k in (
                    keys.run_info(RUN),
                    keys.truth(RUN),
                    keys.sensor_ins(RUN),
                    keys.sensor_gravity(RUN),
                    keys.sample(RUN),
                    keys.fix(RUN, "pf"),
                    keys.control(RUN),
                    keys.status(RUN, "simulator"),
                )
            }
            for p in pubs.values():
                assert p.wait_for_subscribers(5.0)
            sim, matcher, launcher = (Stamper(run_id=RUN, publisher=p) for p in (SIM, "matcher-test", "launcher-test"))

            def put(key: str, msg) -> None:
                data = encode(msg)
                pubs[key].put(data)
                sent.append((key, data))

            put(keys.run_info(RUN), run_info_message(sim))
            for i in range(EPOCHS):
                truth, ins, gravity = epoch_payloads(i)
                put(keys.truth(RUN), sim.make(Truth, **truth))
                put(keys.sensor_ins(RUN), sim.make(InsSolution, **ins))
                put(keys.sensor_gravity(RUN), sim.make(GravitySample, **gravity))
                if i == EPOCHS // 2:
                    pubs[keys.sensor_gravity(RUN)].put(b"\x00garbage")  # trailing bytes: malformed
                if i % 10 == 9:
                    put(keys.sample(RUN), sim.make(Sample, **sample_payload(i // 10, truth["t_ns"])))
                    fix = matcher.make(
                        Fix, matcher="pf", k=i // 10, t_ns=truth["t_ns"], position=truth["position"],
                        covariance=None, matched=True, diagnostics={"ess": 10.5}, compute_ms=1.25,
                    )
                    put(keys.fix(RUN, "pf"), fix)
            eos = {"epochs": EPOCHS, "ins": EPOCHS - 1, "gravity": EPOCHS - 1, "truth": EPOCHS - 1,
                   "sample": EPOCHS // 10 - 1}
            put(keys.control(RUN), sim.make(Control, command="end_of_stream", detail=eos))
            put(keys.status(RUN, "simulator"), sim.make(
                ServiceStatus, service="simulator", state="done", received=0, published=3 * EPOCHS,
                dropped_malformed=0, gaps=0, detail={}))
            put(keys.control(RUN), launcher.make(Control, command="shutdown", detail={}))
            assert wait_until(lambda: statuses.of("status"), 10.0), "no final recorder status"
            status = statuses.of("status")[-1]
        rc, err = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert rc == 0, err[-3000:]
    print(f"recording of {len(sent)} messages in {time.perf_counter() - t0:.2f} s, {out.stat().st_size} bytes")
    return SimpleNamespace(path=out, sent=sent, status=status, stderr=err)


# ------------------------------------------------------------------ recorder
def test_recorder_writes_one_indexed_channel_per_key_with_schemas(recording):
    sent = recording.sent
    with open(recording.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "no summary / chunk index"
        assert summary.statistics.message_count == len(sent)
        topics = [ch.topic for ch in summary.channels.values()]
        assert sorted(topics) == sorted({k for k, _ in sent})  # one channel per key
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            kind = decode(next(d for k, d in sent if k == ch.topic)).KIND
            assert ch.message_encoding == "msgpack" and ch.metadata == {"kind": kind}
            assert (schema.name, schema.encoding) == (f"gravnav.{kind}", "jsonschema")
            assert schema.data == (SCHEMA_DIR / f"{kind}.json").read_bytes()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["gravnav"]["run_id"] == RUN and meta["gravnav"]["schema_version"] == str(SCHEMA_VERSION)
    assert meta["gravnav"]["created"].endswith("Z") and meta["gravnav"]["git_revision"]
    # every payload byte for byte, in the order sent; the malformed one is not there
    assert [(m.topic, m.payload) for m in iter_session(recording.path)] == sent
    assert [m.payload for m in iter_session(recording.path, topics=[keys.sensor_ins(RUN)])] == [
        d for k, d in sent if k == keys.sensor_ins(RUN)
    ]
    assert {m.kind for m in iter_session(recording.path, kinds=["fix", "control"])} == {"fix", "control"}


def test_recorder_counts_malformed_and_reports_no_gaps(recording):
    st = recording.status
    assert (st.service, st.state, st.run_id) == ("recorder", "done", RUN)
    assert st.dropped_malformed == 1 and st.gaps == 0
    assert st.received == len(recording.sent) + 1
    d = st.detail
    assert (d["count_ins"], d["count_gravity"], d["count_truth"]) == (EPOCHS, EPOCHS, EPOCHS)
    assert (d["count_run_info"], d["count_fix"], d["count_control"], d["count_status"]) == (1, EPOCHS // 10, 2, 1)
    assert d["written"] == len(recording.sent) and d["gaps_ins"] == 0 and d["duplicates"] == 0
    assert "event=dropped_malformed" in recording.stderr and "event=recorded" in recording.stderr
    s = summarize(recording.path)
    assert s["complete"] and s["has_summary"] and s["indexed"] and s["problem"] is None
    assert s["compression"] == ["zstd"] and s["chunks"] > 3
    assert s["messages"] == len(recording.sent) and s["gaps"] == 0 and s["undecodable"] == 0
    assert s["topics"][keys.sensor_gravity(RUN)]["count"] == EPOCHS
    assert s["topics"][keys.sensor_ins(RUN)]["publishers"] == [SIM]
    ins_stream = next(r for r in s["streams"] if (r["kind"], r["publisher"]) == ("ins", SIM))
    assert (ins_stream["count"], ins_stream["first_seq"], ins_stream["last_seq"], ins_stream["gaps"]) == (EPOCHS, 0, EPOCHS - 1, 0)
    text = info_text(recording.path)
    assert "complete, summary and chunk index" in text and keys.sensor_ins(RUN) in text and "seq gaps:    0" in text


# ------------------------------------------------------------------ recovery
def test_recover_rewrites_a_truncated_recording(recording, tmp_path):
    data = recording.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(McapSessionError, match="truncated"):
        list(iter_session(cut))
    s = summarize(cut)
    assert not s["complete"] and not s["has_summary"] and "truncated" in s["problem"]
    assert "INCOMPLETE" in info_text(cut)
    fixed = tmp_path / "fixed.mcap"
    report = recover(cut, fixed)
    got = [(m.topic, m.payload) for m in iter_session(fixed)]
    assert 0 < len(got) < len(recording.sent) and got == recording.sent[: len(got)]
    assert report["messages"] == len(got) and not report["source_complete"]
    r = summarize(fixed)
    assert r["complete"] and r["has_summary"] and r["indexed"] and r["gaps"] == 0
    assert r["metadata"]["gravnav"]["run_id"] == RUN and r["metadata"]["gravnav.recovered"]["messages"] == str(len(got))
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    kinds = {summary.schemas[ch.schema_id].name: summary.schemas[ch.schema_id].data for ch in summary.channels.values()}
    assert kinds["gravnav.ins"] == (SCHEMA_DIR / "ins.json").read_bytes()
    # a complete file passes through whole
    assert recover(recording.path, tmp_path / "copy.mcap")["messages"] == len(recording.sent)


# ------------------------------------------------------------------ replayer
def test_replay_reproduces_the_recorded_payloads_under_a_new_run(recording, router):
    recorded = {k: [decode(d) for key, d in recording.sent if key == keyf(RUN)] for k, keyf in
                (("truth", keys.truth), ("ins", keys.sensor_ins), ("gravity", keys.sensor_gravity), ("sample", keys.sample))}
    recorded_order = [decode(d).KIND for k, d in recording.sent if decode(d).KIND in recorded]
    # one message per epoch, as recorded (an unpaced replay batches by default: WIRE.md, Epoch batches)
    proc = spawn("services.replayer", "--run", NEW_RUN, "--mcap", str(recording.path), "--mode", "client", "--connect", router,
                 "--epoch-batch", "1")
    try:
        with client(router, "replay-tester", NEW_RUN) as rt:
            sink = Sink()
            rt.subscribe(keys.everything(NEW_RUN), sink, raw=True)
            assert wait_for_liveliness(rt, ["replayer"], 10.0), "replayer never announced"
            info = fetch_run_info(rt.session, NEW_RUN, timeout_s=5.0)
            rec_info = decode(recording.sent[0][1])
            assert info.run_id == NEW_RUN and payload_fields(info) == payload_fields(rec_info)
            assert not sink.of("ins"), "published before start"
            ctl = rt.publisher(keys.control(NEW_RUN))
            assert ctl.wait_for_subscribers(5.0)
            ctl.put(rt.stamper.make(Control, command="start", detail={}))
            assert wait_until(lambda: sink.of("status"), 10.0), "no done status"
            status = sink.of("status")[-1]
            eos = [m for m in sink.of("control") if m.command == "end_of_stream"]
            ctl.put(rt.stamper.make(Control, command="shutdown", detail={}))
            rc, err = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert rc == 0, err[-3000:]
    replayer_id = status.publisher
    for kind, msgs in recorded.items():
        got = sink.of(kind)
        assert [payload_bits(m) for m in got] == [payload_bits(m) for m in msgs], kind
        assert [m.seq for m in got] == list(range(len(msgs))) and len(msgs) == (EPOCHS // 10 if kind == "sample" else EPOCHS)
        assert {(m.run_id, m.publisher) for m in got} == {(NEW_RUN, replayer_id)} and replayer_id != SIM
    assert [m.KIND for _, m in sink.items if m.KIND in recorded] == recorded_order
    assert len(eos) == 1 and eos[0].detail == {"epochs": EPOCHS, "ins": EPOCHS - 1, "gravity": EPOCHS - 1, "truth": EPOCHS - 1,
                                               "sample": EPOCHS // 10 - 1, "truth_batch": -1, "ins_batch": -1,
                                               "gravity_batch": -1}
    assert [payload_fields(m) for m in sink.of("run_info")] == [payload_fields(rec_info)]
    assert (status.service, status.state, status.dropped_malformed) == ("replayer", "done", 0)
    assert "event=replayed" in err


@pytest.mark.parametrize("case", ["missing", "garbage", "truncated", "corrupt", "no_run_info"])
def test_replayer_rejects_a_bad_file_with_one_line(case, recording, tmp_path):
    path = tmp_path / f"{case}.mcap"
    expected = {
        "missing": "no such file",
        "garbage": "not an MCAP file",
        "truncated": "truncated",
        "corrupt": "corrupt MCAP",
        "no_run_info": "no run_info",
    }[case]
    if case == "garbage":
        path.write_bytes(b"this is not an mcap file at all" * 10)
    elif case == "truncated":
        data = recording.path.read_bytes()
        path.write_bytes(data[: len(data) * 2 // 3])
    elif case == "corrupt":  # flip bytes inside the compressed data of a chunk of sensor data: its CRC fails
        with open(recording.path, "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
            chunk = chunks[len(chunks) // 2]
        data = bytearray(recording.path.read_bytes())
        middle = chunk.chunk_start_offset + chunk.chunk_length // 2
        data[middle : middle + 8] = bytes(b ^ 0x5A for b in data[middle : middle + 8])
        path.write_bytes(bytes(data))
    elif case == "no_run_info":
        with McapSessionWriter(path, metadata={"run_id": RUN}) as w:
            ins = Stamper(run_id=RUN, publisher=SIM).make(InsSolution, **epoch_payloads(1)[1])
            w.write(keys.sensor_ins(RUN), encode(ins), "ins", 1, 1)
    proc = spawn("services.replayer", "--run", NEW_RUN, "--mcap", str(path), "--mode", "client", "--connect", "tcp/127.0.0.1:9")
    rc, err = finish(proc)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert "Traceback" not in err and "--mcap" in lines[0] and expected in lines[0]


# ------------------------------------------------------------------ small units
def test_recorder_rejects_bad_arguments(tmp_path):
    proc = spawn("services.recorder", "--run", "a/b", "--out", str(tmp_path / "x.mcap"))
    rc, err = finish(proc)
    assert rc == 2 and "--run" in err and "Traceback" not in err
    proc = spawn("services.recorder", "--run", RUN, "--out", str(tmp_path / "nodir" / "x.mcap"))
    rc, err = finish(proc)
    assert rc == 2 and "--out" in err and "does not exist" in err


def test_summarize_counts_gaps_and_announced_tails(tmp_path):
    path = tmp_path / "gaps.mcap"
    sim = Stamper(run_id=RUN, publisher=SIM)
    with McapSessionWriter(path, metadata={"run_id": RUN}) as w:
        for i in range(6):
            msg = sim.make(GravitySample, **epoch_payloads(i)[2])
            if i != 2:  # seq 2 lost
                w.write(keys.sensor_gravity(RUN), encode(msg), "gravity", 10 + i, msg.stamp_ns, msg.seq)
        eos = sim.make(Control, command="end_of_stream", detail={"epochs": 8, "gravity": 7})  # 6, 7 never came
        w.write(keys.control(RUN), encode(eos), "control", 20, eos.stamp_ns)
        with pytest.raises(ValueError, match="kind"):
            w.write(keys.control(RUN), b"", "nope", 21, 21)
    s = summarize(path)
    assert s["gaps"] == 3 and s["messages"] == 6 and s["start_ns"] == 10 and s["end_ns"] == 20
    row = next(r for r in s["streams"] if r["kind"] == "gravity")
    assert (row["count"], row["first_seq"], row["last_seq"], row["gaps"]) == (5, 0, 5, 3)
    assert "gravity/sim-test: seq 0..5, 5 received, 3 missing" in info_text(path)


class _FakePublisher:
    def __init__(self, key: str, log: list):
        self.key, self._log = key, log

    def has_subscribers(self) -> bool:
        return True

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        return True

    def put(self, msg) -> None:
        self._log.append((time.monotonic(), self.key, msg))


class _FakeRuntime:
    """Just what publish_stream uses of a ServiceRuntime, recording what is put."""

    def __init__(self, run: str):
        self.stamper = Stamper(run_id=run, publisher="fake-source")
        self.stop_requested = threading.Event()
        self.log = logging.getLogger("test.stream_source")
        self.puts: list = []

    def publisher(self, key: str):
        return _FakePublisher(key, self.puts)

    def wait_stop(self, timeout_s=None) -> bool:
        return self.stop_requested.wait(timeout_s)


def test_publish_stream_paces_by_the_run_clock_and_stops_on_request():
    rt = _FakeRuntime(RUN)
    info = run_info_message(rt.stamper)
    epochs = [tuple(dict(p, t_ns=100_000_000 * i) for p in epoch_payloads(i)) for i in range(5)]  # 0.4 s of run clock
    detail = publish_stream(rt, RUN, info, epochs, realtime=2.0, log=None)
    assert detail == {"epochs": 5, "ins": 4, "gravity": 4, "truth": 4, "sample": -1,  # paced: never batched
                      "truth_batch": -1, "ins_batch": -1, "gravity_batch": -1}
    stream = [(t, m) for t, k, m in rt.puts if m.KIND in ("truth", "ins", "gravity")]
    assert [m.KIND for _, m in stream] == ["truth", "ins", "gravity"] * 5
    assert rt.puts[0][2] is info and rt.puts[-1][2].command == "end_of_stream"
    elapsed = stream[-1][0] - stream[0][0]
    assert 0.19 <= elapsed < 0.4, elapsed  # 0.4 s / 2
    # as fast as possible with realtime 0; a stop request cuts the stream and says so
    rt = _FakeRuntime(RUN)
    t0 = time.monotonic()
    assert publish_stream(rt, RUN, info, epochs, realtime=0.0)["epochs"] == 5
    assert time.monotonic() - t0 < 0.1
    rt = _FakeRuntime(RUN)

    def stopping():
        for i, e in enumerate(epochs):
            if i == 2:
                rt.stop_requested.set()
            yield e

    assert publish_stream(rt, RUN, info, stopping(), realtime=0.0) == {"epochs": 2, "ins": 1, "gravity": 1, "truth": 1, "sample": -1,
                                                                    "truth_batch": -1, "ins_batch": -1,
                                                                    "gravity_batch": -1, "stopped": True}
    with pytest.raises(ValueError, match="realtime"):
        publish_stream(rt, RUN, info, epochs, realtime=-1.0)


def test_recorder_stops_cleanly_on_sigterm(router, tmp_path):
    out = tmp_path / "term.mcap"
    proc = spawn("services.recorder", "--run", "rec-term", "--out", str(out), "--mode", "client", "--connect", router)
    try:
        with client(router, "term-tester", "rec-term") as rt:
            assert wait_for_liveliness(rt, ["recorder"], 10.0)
            statuses = Sink()
            rt.subscribe(keys.status("rec-term", "recorder"), statuses, raw=True)
            pub = rt.publisher(keys.sensor_gravity("rec-term"))
            assert pub.wait_for_subscribers(5.0)
            sim = Stamper(run_id="rec-term", publisher=SIM)
            for i in range(10):
                pub.put(sim.make(GravitySample, **epoch_payloads(i)[2]))
            time.sleep(0.3)  # let them land before the signal
            proc.send_signal(signal.SIGTERM)
            rc, err = finish(proc)
            assert wait_until(lambda: statuses.of("status"), 2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert rc == 0, err[-3000:]
    assert "reason=signal" in err
    s = summarize(out)
    assert s["complete"] and s["has_summary"] and s["messages"] == 10 and s["gaps"] == 0
    assert statuses.of("status")[-1].detail["count_gravity"] == 10


def test_a_session_in_segments_counts_a_message_recorded_in_both_once(tmp_path):
    """The resend after a recorder's restart puts a message in two segments: info and summary count it once."""
    from services.files.segments import iter_recorded

    sim = Stamper(run_id=RUN, publisher=SIM)
    msgs = [sim.make(GravitySample, **epoch_payloads(i)[2]) for i in range(6)]
    with McapSessionWriter(tmp_path / "session.mcap", metadata={"run_id": RUN}) as w:
        for i in range(4):
            w.write(keys.sensor_gravity(RUN), encode(msgs[i]), "gravity", 10 + i, msgs[i].stamp_ns, msgs[i].seq)
    with McapSessionWriter(tmp_path / "session-1.mcap", metadata={"run_id": RUN}) as w:
        for i in range(2, 6):  # 2 and 3 again (published again, as they were), then 4 and 5
            w.write(keys.sensor_gravity(RUN), encode(msgs[i]), "gravity", 20 + i, msgs[i].stamp_ns, msgs[i].seq)
    from services.files.mcap_reader import summarize_files

    s = summarize_files([tmp_path / "session.mcap", tmp_path / "session-1.mcap"])
    assert s["messages"] == 6 and s["repeated"] == 2 and s["gaps"] == 0
    assert [f["messages"] for f in s["files"]] == [4, 2] and [f["repeated"] for f in s["files"]] == [0, 2]
    row = next(r for r in s["streams"] if r["kind"] == "gravity")
    assert (row["count"], row["duplicates"]) == (6, 0)
    text = info_text(tmp_path / "session.mcap")
    assert "2 segments" in text and "repeated:    2 messages recorded in two segments" in text
    assert "6 over" in text.split("messages:")[1].split("\n")[0]
    assert len(list(iter_recorded(tmp_path / "session.mcap"))) == 6  # the replay reads the same six
    assert summarize(tmp_path / "session.mcap")["repeated"] == 0  # one file alone: nothing to compare with


class _FakeClock:
    """A monotonic clock that only moves when the drain waits; payloads 'arrive' at given times."""

    def __init__(self, arrivals=()):
        self.now, self.arrivals = 100.0, sorted(arrivals)
        self.stop_requested = threading.Event()
        self.recorder = SimpleNamespace(last_payload_at=self.now)

    def __call__(self) -> float:
        return self.now

    def wait_stop(self, timeout_s: float) -> bool:
        self.now += timeout_s
        while self.arrivals and self.arrivals[0] <= self.now:
            self.recorder.last_payload_at = self.arrivals.pop(0)
        return False


@pytest.mark.parametrize(("arrivals", "ends_at"), [
    ((), 100.1),                              # nothing in flight: quiet after 0.1 s, not the whole grace
    ((100.05, 100.12, 100.2), 100.3),         # messages still landing: 0.1 s after the last of them
    ((100.05 + 0.05 * i for i in range(40)), 100.5),  # never quiet: the grace bounds it
])
def test_recorder_drains_after_shutdown_until_quiet_within_the_grace(arrivals, ends_at):
    from services.recorder import drain

    clock = _FakeClock(arrivals)
    drain(clock, clock.recorder, grace_s=0.5, quiet_s=0.1, clock=clock)
    assert clock.now == pytest.approx(ends_at, abs=1e-9)
