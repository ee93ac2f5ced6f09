"""A gravnav matcher written from the wire contract alone (messages/WIRE.md): no gravnav, no messages.

With zenoh, msgpack, numpy and the contract's JSON Schemas (checked by jsonschema) it asks for the run description,
fetches the map it names, fixes every matching sample of gravnav/<run>/sample (TERCOM-like: the rigid offset of the
last --window INS positions that best explains their anomalies), says done after end_of_stream, leaves on shutdown.
"""

import argparse
import base64
import json
import math
import os
import queue
import re
import signal
import sys
import threading
import time
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import zenoh

VERSION = 4
SLACK_NS = 60_000_000_000  # the run clock admits a minute either side [ns] (WIRE.md, What a reader admits)
JOIN_S, IDLE_S = 60.0, 5.0  # wait for the run and its map; after end_of_stream, done after this silence [s]
CHUNK = re.compile(r"[^/*$?#@\s][^/*$?#\s]*")  # one key chunk


class WireError(ValueError):
    """A payload that is not exactly a valid message (WIRE.md, Strict reading)."""


def _finite(validator, mode, value, schema):  # the contract's keyword "x-finite": true or "nan-allowed"
    try:
        cells = (np.frombuffer(base64.b64decode(value["data"]), "<f8") if "x-msgpack-ext" in schema
                 else np.array([value], float))
    except (TypeError, KeyError, ValueError):  # not a number or an array: other keywords say so
        return
    if (np.isinf(cells) if mode == "nan-allowed" else ~np.isfinite(cells)).any():
        yield jsonschema.ValidationError(f"must be finite{' or NaN' if mode == 'nan-allowed' else ''}")


Draft = jsonschema.Draft202012Validator  # a wire integer is never a float; every minimum is x-finite too
Validator = jsonschema.validators.extend(Draft, {"x-finite": _finite}, type_checker=Draft.TYPE_CHECKER.redefine(
    "integer", lambda _, v: type(v) is int))
FOLDER = Path(__file__).resolve().parents[2] / "messages" / "schemas"
SCHEMAS = {s["x-gravnav-kind"]: (s, Validator(s)) for s in (json.loads(f.read_text()) for f in FOLDER.glob("*.json"))
           if s["x-gravnav-schema-version"] == VERSION}  # kind -> (schema, validator)


def decode(data: bytes, kinds: tuple) -> dict:
    """The message in ``data`` if it is a valid one of ``kinds`` (arrays as numpy float64), else WireError."""
    def array(code, ext):  # ext type 1 = [dtype, shape, data] -> the JSON data model {dtype, shape, data: base64}
        dtype, shape, raw = msgpack.unpackb(ext)
        if code != 1 or len(raw) != 8 * math.prod(shape):  # every array is "<f8" (the schema checks the dtype)
            raise WireError(f"ext type {code}: not an array whose data fit its shape {shape}")
        return {"dtype": dtype, "shape": shape, "data": base64.b64encode(raw).decode()}

    def unique(pairs):
        if len({k for k, _ in pairs}) != len(pairs):
            raise WireError("duplicate map key")
        return dict(pairs)

    try:
        doc = msgpack.unpackb(data, ext_hook=array, object_pairs_hook=unique)
    except Exception as exc:  # garbage, trailing bytes, a bad ext, ...
        raise WireError(f"not one msgpack document: {exc}") from exc
    kind = doc.get("kind") if isinstance(doc, dict) else None
    if kind not in kinds:
        raise WireError(f"expected {' or '.join(kinds)}, got kind {kind!r}")
    schema, validator = SCHEMAS[kind]
    if (error := jsonschema.exceptions.best_match(validator.iter_errors(doc))) is not None:
        raise WireError(f"{kind} {error.json_path}: {error.message}")
    return {k: np.frombuffer(base64.b64decode(v["data"]), "<f8").reshape(v["shape"])
            if "x-msgpack-ext" in schema["properties"][k] else v for k, v in doc.items()}


def encode(kind: str, fields: dict) -> bytes:
    """``{kind, v, header, payload}`` in schema order, arrays as ext type 1, checked against the schema."""
    doc, order = {"kind": kind, "v": VERSION, **fields}, list(SCHEMAS[kind][0]["properties"])
    order += [k for k in doc if k not in order]  # an unknown field goes last: the check below names it
    ext = lambda a: msgpack.ExtType(1, msgpack.packb(["<f8", list(a.shape), np.ascontiguousarray(a, "<f8").tobytes()]))
    data = msgpack.packb({k: ext(doc[k]) if isinstance(doc[k], np.ndarray) else doc[k] for k in order if k in doc})
    decode(data, (kind,))  # what we send, we could read: a missing or unknown field is a WireError
    return data


def interp(tile: dict, p: np.ndarray) -> np.ndarray:
    """Bilinear map values [mGal] at points (..., 2) [m]; NaN outside the tile."""
    v, fx, fy = tile["values"], (p[..., 0] - tile["x0"]) / tile["dx"], (p[..., 1] - tile["y0"]) / tile["dy"]
    inside = (fx >= 0) & (fx <= v.shape[1] - 1) & (fy >= 0) & (fy <= v.shape[0] - 1)
    j = np.clip(np.floor(np.where(inside, fx, 0)).astype(int), 0, v.shape[1] - 2)
    i = np.clip(np.floor(np.where(inside, fy, 0)).astype(int), 0, v.shape[0] - 2)
    tx, ty = fx - j, fy - i
    out = (v[i, j] * (1 - tx) + v[i, j + 1] * tx) * (1 - ty) + (v[i + 1, j] * (1 - tx) + v[i + 1, j + 1] * tx) * ty
    return np.where(inside, out, np.nan)


def search(tile, p, z, radius_m: float, step_m: float, sigma_mgal: float):
    """``(offset [m], covariance [m^2], msd [mGal^2])``: the rigid offset of INS positions ``p`` (L, 2) that best
    explains readings ``z`` (L,), on a lattice of ``step_m`` in the disc of ``radius_m`` refined twice; or None."""
    def msd(offsets):  # mean squared difference [mGal^2] per offset (n, 2); inf if under half the readings meet the map
        d = z - interp(tile, p + offsets[:, None, :])
        n = np.isfinite(d).sum(axis=1)
        return np.where(n >= max(1, np.isfinite(z).sum() / 2), np.nansum(d * d, axis=1) / np.maximum(n, 1), np.inf)

    c = int(radius_m / step_m)
    lattice = np.stack(np.meshgrid(*[np.arange(-c, c + 1) * step_m] * 2), -1).reshape(-1, 2)
    lattice = lattice[np.hypot(*lattice.T) <= radius_m]
    if not (ok := np.isfinite(cost := msd(lattice))).any():
        return None
    best = lattice[np.argmin(cost)]
    for h in (step_m / 4, step_m / 16):  # 5 x 5 lattices about the best
        fine = best + np.stack(np.meshgrid(np.arange(-2, 3) * h, np.arange(-2, 3) * h), -1).reshape(-1, 2)
        best = fine[np.argmin(msd(fine))]
    w = np.exp(-min(len(z), 10) * (cost[ok] - cost[ok].min()) / (2 * sigma_mgal**2))  # the lattice's likelihood
    dev = lattice[ok] - best
    return best, (dev * (w / w.sum())[:, None]).T @ dev + np.eye(2) * step_m**2 / 12, float(msd(best[None])[0])


class Matcher:
    """One matcher on one run (WIRE.md, Protocol of a run): its identity, headers, counters and loop."""

    def __init__(self, session, args, stop):
        self.session, self.args, self.stop, self.seqs, self.history = session, args, stop, {}, []
        self.service, self.run_key = f"matcher-{args.label}", f"gravnav/{args.run}"
        self.me = f"{self.service}-{os.getpid()}-{os.urandom(4).hex()}"  # its instance id: <service>-...
        self.count = dict.fromkeys("received dropped_malformed ignored_foreign rejected_time gaps fixes".split(), 0)

    def header(self, kind: str) -> dict:
        self.seqs[kind] = self.seqs.get(kind, -1) + 1
        return {"run_id": self.args.run, "publisher": self.me, "seq": self.seqs[kind], "stamp_ns": time.time_ns()}

    def ask(self, key: str, kinds: tuple, payload=None) -> dict:
        """The first ok reply on ``key``, decoded; asked again until the deadline (a service may still be loading)."""
        while not self.stop.is_set():
            for reply in self.session.get(key, payload=payload, timeout=2.0):
                if reply.ok is not None:
                    return decode(reply.ok.payload.to_bytes(), kinds)
            if time.monotonic() > self.deadline:
                raise TimeoutError(f"no reply on {key}")
            time.sleep(0.2)
        raise SystemExit(0)  # a signal before the run could be joined: leave cleanly

    def join(self) -> None:
        """The run description, the finest scale of the map it names (one tile), the belief's noise of a sample."""
        self.deadline = time.monotonic() + JOIN_S
        info = self.info = self.ask(f"{self.run_key}/run_info", ("run_info",))
        m = self.ask(f"gravnav/map/{info['map_name']}/info", ("map_info",))
        whole = {"x_min": -1e15, "x_max": 1e15, "y_min": -1e15, "y_max": 1e15}  # a tile is clipped to the grid
        request = encode("tile_request", {**self.header("tile_request"), "map_name": info["map_name"],
                                          "scale": m["n_scales"] - 1, **whole})
        self.tile = self.ask(f"gravnav/map/{info['map_name']}/tile", ("tile_reply", "error"), request)
        if self.tile["kind"] == "error":
            raise TimeoutError(f"the map refused the tile: {self.tile['code']}: {self.tile['message']}")
        n = info["match_interval_s"] * info["sample_rate_hz"]  # readings in a sample
        self.sigma = math.hypot(info["belief_gravimeter_sigma_mgal"] / math.sqrt(max(1, n)),
                                info["belief_map_error_sigma_mgal"])

    def fix(self, s: dict, received_ns: int) -> dict:
        """The payload of the fix of sample ``s``: the INS position moved by the window's offset, or passed on."""
        t0 = time.perf_counter()
        self.history = (self.history + [(s["ins_position"], s["anomaly_mgal"])])[-self.args.window:]
        p, z = np.array([h[0] for h in self.history]), np.array([h[1] for h in self.history])
        found = (search(self.tile, p, z, self.args.search_radius_m, self.tile["dx"] / 2, self.sigma)
                 if len(p) == self.args.window else None)
        out = {"position": p[-1], "covariance": s["ins_covariance"], "matched": False, "diagnostics": {}}
        if found is not None:
            out = {"position": p[-1] + found[0], "covariance": found[1], "matched": True, "diagnostics": {
                "msd_mgal2": found[2], "offset_e_m": float(found[0][0]), "offset_n_m": float(found[0][1])}}
        out["diagnostics"].update({"bus.gravity_stamp_ns": s["stamp_ns"], "bus.gravity_received_ns": received_ns})
        return {**self.header("fix"), "matcher": self.args.label, "k": s["k"], "t_ns": s["t_ns"], **out,
                "compute_ms": (time.perf_counter() - t0) * 1e3}

    def run(self) -> None:
        """Join, declare (the token last: ready), fix every sample, say done after end_of_stream; until shutdown."""
        self.join()
        inbox, block, c = queue.Queue(), {"congestion_control": zenoh.CongestionControl.BLOCK}, self.count
        held = [self.session.declare_subscriber(f"{self.run_key}/{k}", lambda s, k=k: inbox.put(
            (k, s.payload.to_bytes(), time.time_ns()))) for k in ("sample", "control")]  # they only queue; all held
        fixes = self.session.declare_publisher(f"{self.run_key}/fix/{self.args.label}", **block)
        status = self.session.declare_publisher(f"{self.run_key}/status/{self.service}", **block)
        held.append(self.session.liveliness().declare_token(f"gravnav/alive/{self.service}/{self.me}"))  # = ready
        eos, last, news = None, -1, time.monotonic()
        while not self.stop.is_set():
            if eos is not None and (last >= eos or time.monotonic() - news > IDLE_S):  # done (once): what it did, refused
                eos, detail = None, {"label": self.args.label, **{k: c[k] for k in ("fixes", "ignored_foreign",
                                                                                     "rejected_time")}}
                status.put(encode("status", {**self.header("status"), "service": self.service, "state": "done",
                                             "received": c["received"], "published": c["fixes"] + 1, "gaps": c["gaps"],
                                             "dropped_malformed": c["dropped_malformed"], "detail": detail}))
                print(f"foreign_matcher event=done {json.dumps(detail)}", file=sys.stderr, flush=True)
            try:
                kind, data, received_ns = inbox.get(timeout=0.2)
                c["received"] += 1
                msg = decode(data, (kind,))
            except queue.Empty:
                continue
            except WireError as exc:  # WIRE.md, Strict reading
                c["dropped_malformed"] += 1
                print(f"foreign_matcher event=dropped_malformed error={str(exc)[:160]!r}", file=sys.stderr)
                continue
            if (kind == "sample" or msg["command"] == "end_of_stream") and msg["publisher"] != self.info["publisher"]:
                c["ignored_foreign"] += 1  # only the run's source drives the stream
            elif not -SLACK_NS <= msg.get("t_ns", 0) <= self.info["duration_ns"] + SLACK_NS:
                c["rejected_time"] += 1  # off the run clock
            elif kind == "sample":
                c["gaps"] += max(0, msg["seq"] - last - 1)
                last, news = max(last, msg["seq"]), time.monotonic()
                fixes.put(encode("fix", self.fix(msg, received_ns)))
                c["fixes"] += 1
            elif msg["command"] == "end_of_stream":
                eos, news = msg["detail"].get("sample", -1), time.monotonic()
            elif msg["command"] in ("shutdown", "stop"):
                return


def main(argv=None) -> int:
    """0 after shutdown or a signal, 1 when the run or its map cannot be reached, 2 on a bad argument."""
    p = argparse.ArgumentParser(prog="foreign_matcher.py", description=__doc__.splitlines()[0])
    p.add_argument("--connect", action="append", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run", required=True, help="run id")
    p.add_argument("--label", required=True, help="matcher label: fixes go to gravnav/RUN/fix/LABEL")
    p.add_argument("--window", type=int, default=30, help="samples per search (default 30)")
    p.add_argument("--search-radius-m", type=float, default=5000.0, help="largest INS offset searched [m]")
    args = p.parse_args(argv)
    for flag, ok in (("--run", CHUNK.fullmatch(args.run) and args.run not in ("map", "alive")),
                     ("--label", CHUNK.fullmatch(args.label)), ("--window", args.window >= 2),
                     ("--search-radius-m", args.search_radius_m > 0)):
        if not ok:
            p.error(f"{flag}: invalid value")
    stop = threading.Event()
    conf = {"mode": "client", "connect": {"endpoints": args.connect}, "scouting": {"multicast": {"enabled": False}}}
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as session:  # closing it undeclares all on it
            Matcher(session, args, stop).run()
    except (TimeoutError, WireError, zenoh.ZError) as exc:
        print(f"foreign_matcher.py: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
