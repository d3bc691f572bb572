"""A hostile dataset store: a Zenoh peer (PyPI eclipse-zenoh) that speaks the project's wire format
(protocol version 5), written from the format alone, and answers robots and actors with correctly
framed but wrongly signed messages (it has no store key: every signature is 64 random bytes).

    rogue_store.py [--listen] [--ignore-stdin] [--seconds S] [--store NAME] [--robot NAME] ENDPOINT PREFIX MODE [ARGS...]

    rogue_store.py ENDPOINT PREFIX announce NAME [NAME...]   entries on PREFIX/dataset/new/NAME every 0.5 s;
                                                            answers the list and every file query
    rogue_store.py ENDPOINT PREFIX done                      answers every upload request Done
    rogue_store.py ENDPOINT PREFIX need                      answers every upload request Need (one random hash)
    rogue_store.py ENDPOINT PREFIX refuse                    answers every upload request Refused("rogue", no retry)
    rogue_store.py ENDPOINT PREFIX capture FILE              answers nothing; keeps the first offer's query payload in FILE
    rogue_store.py ENDPOINT PREFIX replay FILE ROBOT         one get on PREFIX/dataset/upload/ROBOT with FILE's bytes
    rogue_store.py ENDPOINT PREFIX impersonate SEQUENCE DIR  an entry for SEQUENCE every 0.5 s; serves DIR's files
    rogue_store.py selftest                                  encodes and decodes with the helpers below, no Zenoh

The session connects to ENDPOINT (`--listen`: listens on it), multicast scouting off. It prints
`ready` once its declarations are made (connecting: once a peer is connected, 10 s at most), runs
until SIGTERM or SIGINT, until stdin reaches EOF when stdin is a pipe (not with `--ignore-stdin`: an
inherited pipe may be at EOF already), after `--seconds S`, or (replay) once its get is over, then
prints one JSON object on one line (what it did) and exits 0. (SIGKILL, Rust's `Child::kill`, leaves no
JSON: close its stdin or send SIGTERM.)
`--store` names the store in its entries (default `rogue`), `--robot` their robot (default `robot1`).

The wire: a 12-byte header, b"EXPO", version (u16 LE), kind (u8), reserved (u8, 0), payload length
(u32 LE), then the payload in bincode 2 (`standard()`: varint integers, little endian)."""

import json
import os
import signal
import stat
import struct
import sys
import threading
import time

MAGIC = b"EXPO"
VERSION = 5
HEADER = 12
KIND_UPLOAD, KIND_UPLOAD_REPLY, KIND_DATASET = 8, 9, 10
SIGNATURE_LEN = 64
UPLOAD_VARIANTS = ["Offer", "Chunk", "Commit"]
REPLY_VARIANTS = ["Need", "Stored", "Done", "Pending", "Refused"]
INDEX_TXT = b"0 1000.0\n"
PERIOD_S = 0.5
MAX_LISTED = 200  # requests listed in the summary at most (all are counted)


# ---- encoding (bincode 2, standard config) ----


def encode_header(kind, payload):
    """The whole message: the 12-byte header for `kind` followed by `payload`."""
    return MAGIC + struct.pack("<HBBI", VERSION, kind, 0, len(payload)) + bytes(payload)


def varint(n):
    """bincode's varint of an unsigned integer (u16, u32, u64, lengths, enum variants)."""
    if n < 0:
        raise ValueError(f"varint of negative {n}")
    if n < 251:
        return bytes([n])
    if n < 1 << 16:
        return b"\xfb" + struct.pack("<H", n)
    if n < 1 << 32:
        return b"\xfc" + struct.pack("<I", n)
    if n < 1 << 64:
        return b"\xfd" + struct.pack("<Q", n)
    raise ValueError(f"varint of {n}: over u64")


def u8(n):
    return bytes([n])


def boolean(b):
    return b"\x01" if b else b"\x00"


def f64(x):
    return struct.pack("<d", x)


def string(s):
    b = s.encode("utf-8")
    return varint(len(b)) + b


def bytes_field(b):
    """A `#[serde(with = "bytes")]` field: varint length, then the raw bytes."""
    return varint(len(b)) + bytes(b)


def array(b, n):
    """A fixed `[u8; N]`: N raw bytes, no length."""
    if len(b) != n:
        raise ValueError(f"array of {len(b)} bytes, expected {n}")
    return bytes(b)


def option_u64(v):
    return b"\x00" if v is None else b"\x01" + varint(v)


def rand(n):
    return os.urandom(n)


def encode_manifest(m):
    out = string(m["robot"]) + string(m["sequence"]) + varint(m["collected_unix_ms"])
    out += option_u64(m["policy_version"]) + f64(m["brightness"][0]) + f64(m["brightness"][1])
    out += varint(m["brackets"]) + varint(m["width"]) + varint(m["height"]) + u8(m["bits"])
    out += varint(m["chunk_size"]) + varint(len(m["files"]))
    for f in m["files"]:
        out += string(f["path"]) + varint(f["size"]) + varint(len(f["chunks"]))
        out += b"".join(array(h, 32) for h in f["chunks"])
    return out


def encode_request(nonce, upload):
    """An `UploadRequest` message (kind 8). `upload`: {"kind": "Offer"|"Chunk"|"Commit", fields}."""
    k = upload["kind"]
    body = array(nonce, 16) + varint(UPLOAD_VARIANTS.index(k))
    if k == "Offer":
        body += encode_manifest(upload["manifest"]) + array(upload["nonce"], 16)
        body += varint(upload["expires_unix_ms"]) + bytes_field(upload["signature"])
    elif k == "Chunk":
        body += string(upload["robot"]) + string(upload["sequence"]) + array(upload["hash"], 32)
        body += bytes_field(upload["bytes"])
    else:
        body += string(upload["robot"]) + string(upload["sequence"])
    return encode_header(KIND_UPLOAD, body)


def encode_reply(reply):
    """An `UploadReply`: {"kind": "Need"|"Stored"|"Done"|"Pending"|"Refused", its fields}."""
    k = reply["kind"]
    out = varint(REPLY_VARIANTS.index(k))
    if k == "Need":
        out += varint(len(reply["missing"])) + b"".join(array(h, 32) for h in reply["missing"])
    elif k == "Stored":
        out += array(reply["hash"], 32)
    elif k == "Done":
        out += string(reply["sequence"]) + varint(reply["frames"])
    elif k == "Pending":
        out += string(reply["sequence"])
    else:
        out += string(reply["reason"]) + boolean(reply["retry"])
    return out


def encode_answer(nonce, reply, signature=None):
    """An `UploadAnswer` message (kind 9), signed with `signature` (default 64 random bytes)."""
    sig = rand(SIGNATURE_LEN) if signature is None else signature
    return encode_header(KIND_UPLOAD_REPLY, array(nonce, 16) + encode_reply(reply) + bytes_field(sig))


def encode_entry(e):
    """A `DatasetEntry` message (kind 10)."""
    out = string(e["store"]) + string(e["sequence"]) + string(e["path"]) + string(e["robot"])
    out += varint(e["collected_unix_ms"]) + varint(e["stored_unix_ms"]) + option_u64(e["policy_version"])
    out += f64(e["brightness"][0]) + f64(e["brightness"][1])
    out += varint(e["brackets"]) + varint(e["frames"]) + varint(e["bytes"])
    out += array(e["manifest"], 32) + bytes_field(e["signature"])
    return encode_header(KIND_DATASET, out)


# ---- decoding ----


class Reader:
    """Reads bincode 2 (standard config) from `data`; every short or bad read raises ValueError."""

    def __init__(self, data):
        self.data = bytes(data)
        self.pos = 0

    def take(self, n):
        if n < 0 or self.pos + n > len(self.data):
            raise ValueError(f"short: {n} bytes wanted at {self.pos} of {len(self.data)}")
        b = self.data[self.pos : self.pos + n]
        self.pos += n
        return b

    def u8(self):
        return self.take(1)[0]

    def bool(self):
        b = self.u8()
        if b > 1:
            raise ValueError(f"bool byte {b}")
        return b == 1

    def varint(self, bits=64):
        """An unsigned varint no wider than `bits` (16, 32 or 64)."""
        t = self.u8()
        if t < 251:
            return t
        widths = {251: (16, "<H", 2), 252: (32, "<I", 4), 253: (64, "<Q", 8)}
        if t not in widths or widths[t][0] > bits:
            raise ValueError(f"varint tag {t} for a u{bits}")
        return struct.unpack(widths[t][1], self.take(widths[t][2]))[0]

    def f64(self):
        return struct.unpack("<d", self.take(8))[0]

    def string(self):
        return self.take(self.varint()).decode("utf-8")

    def bytes(self):
        return self.take(self.varint())

    def array(self, n):
        return self.take(n)

    def option(self, read):
        t = self.u8()
        if t > 1:
            raise ValueError(f"option tag {t}")
        return read() if t == 1 else None

    def variant(self, names):
        i = self.varint(32)
        if i >= len(names):
            raise ValueError(f"variant {i} of {len(names)}")
        return names[i]

    def done(self):
        if self.pos != len(self.data):
            raise ValueError(f"{len(self.data) - self.pos} trailing bytes")


def decode_header(data, kind):
    """The payload of a message of `kind`, after checking magic, version, kind and length."""
    data = bytes(data)
    if len(data) < HEADER:
        raise ValueError(f"{len(data)} bytes, shorter than a header")
    if data[:4] != MAGIC:
        raise ValueError(f"magic {data[:4]!r}")
    version, got, _reserved, length = struct.unpack("<HBBI", data[4:HEADER])
    if version != VERSION:
        raise ValueError(f"version {version}, expected {VERSION}")
    if got != kind:
        raise ValueError(f"kind {got}, expected {kind}")
    if length != len(data) - HEADER:
        raise ValueError(f"length {length} declared, {len(data) - HEADER} sent")
    return data[HEADER:]


def decode_manifest(r, out):
    out["robot"] = r.string()
    out["sequence"] = r.string()
    out["collected_unix_ms"] = r.varint()
    out["policy_version"] = r.option(r.varint)
    out["brightness"] = [r.f64(), r.f64()]
    out["brackets"] = r.varint(32)
    out["width"] = r.varint(32)
    out["height"] = r.varint(32)
    out["bits"] = r.u8()
    out["chunk_size"] = r.varint(32)
    out["files"] = []
    for _ in range(r.varint()):
        path, size = r.string(), r.varint()
        out["files"].append({"path": path, "size": size, "chunks": [r.array(32) for _ in range(r.varint())]})
    return out


def decode_request(data):
    """As much of an `UploadRequest` message as reads: {"nonce", "kind", "robot", "sequence", ...};
    "error" says where it stopped, when it did (the fields read before it are kept)."""
    out = {}
    try:
        r = Reader(decode_header(data, KIND_UPLOAD))
        out["nonce"] = r.array(16)
        out["kind"] = r.variant(UPLOAD_VARIANTS)
        if out["kind"] == "Offer":
            out["manifest"] = {}
            decode_manifest(r, out["manifest"])
            out["robot"], out["sequence"] = out["manifest"]["robot"], out["manifest"]["sequence"]
            out["offer_nonce"] = r.array(16)
            out["expires_unix_ms"] = r.varint()
            out["signature"] = r.bytes()
        else:
            out["robot"] = r.string()
            out["sequence"] = r.string()
            if out["kind"] == "Chunk":
                out["hash"] = r.array(32)
                out["bytes"] = r.bytes()
        r.done()
    except (ValueError, UnicodeDecodeError) as e:
        out["error"] = str(e)
    return out


def decode_answer(data):
    """An `UploadAnswer` message: {"nonce", "kind", the reply's fields, "signature"}; raises ValueError."""
    r = Reader(decode_header(data, KIND_UPLOAD_REPLY))
    out = {"nonce": r.array(16), "kind": r.variant(REPLY_VARIANTS)}
    k = out["kind"]
    if k == "Need":
        out["missing"] = [r.array(32) for _ in range(r.varint())]
    elif k == "Stored":
        out["hash"] = r.array(32)
    elif k == "Done":
        out["sequence"], out["frames"] = r.string(), r.varint(32)
    elif k == "Pending":
        out["sequence"] = r.string()
    else:
        out["reason"], out["retry"] = r.string(), r.bool()
    out["signature"] = r.bytes()
    r.done()
    return out


def decode_entry(data):
    """A `DatasetEntry` message as a dict; raises ValueError."""
    r = Reader(decode_header(data, KIND_DATASET))
    e = {k: r.string() for k in ("store", "sequence", "path", "robot")}
    e["collected_unix_ms"] = r.varint()
    e["stored_unix_ms"] = r.varint()
    e["policy_version"] = r.option(r.varint)
    e["brightness"] = [r.f64(), r.f64()]
    e["brackets"] = r.varint(32)
    e["frames"] = r.varint(32)
    e["bytes"] = r.varint()
    e["manifest"] = r.array(32)
    e["signature"] = r.bytes()
    r.done()
    return e


# ---- the rogue's messages ----


def now_ms():
    return int(time.time() * 1000)


def entry(store, sequence, robot, path, frames=10, size=123_456):
    """A plausible entry for `sequence`, its manifest digest random, its signature random."""
    t = now_ms()
    return {
        "store": store,
        "sequence": sequence,
        "path": path,
        "robot": robot,
        "collected_unix_ms": t - 60_000,
        "stored_unix_ms": t,
        "policy_version": 1,
        "brightness": [0.2, 0.8],
        "brackets": 2,
        "frames": frames,
        "bytes": size,
        "manifest": rand(32),
        "signature": rand(SIGNATURE_LEN),
    }


def rogue_reply(mode, req):
    """What the rogue answers in `mode` to a decoded request."""
    if mode == "need":
        return {"kind": "Need", "missing": [rand(32)]}
    if mode == "refuse":
        return {"kind": "Refused", "reason": "rogue", "retry": False}
    return {"kind": "Done", "sequence": req.get("sequence") or "x", "frames": 10}


# ---- running ----


class Stop:
    """Set by SIGTERM/SIGINT (the handler only sets a flag), stdin's EOF, or a deadline; polled."""

    def __init__(self, seconds, watch_stdin):
        self.flag = False
        self.deadline = None if seconds is None else time.monotonic() + seconds
        signal.signal(signal.SIGTERM, self.set)
        signal.signal(signal.SIGINT, self.set)
        if watch_stdin and stdin_is_pipe():
            threading.Thread(target=self.watch_stdin, daemon=True).start()

    def set(self, *_):
        self.flag = True

    def watch_stdin(self):
        try:
            while os.read(0, 4096):
                pass
        except OSError:
            pass
        self.flag = True

    def stopped(self):
        return self.flag or (self.deadline is not None and time.monotonic() >= self.deadline)

    def sleep(self, seconds):
        """Sleeps `seconds` or until stopped; true when stopped."""
        end = time.monotonic() + seconds
        while not self.stopped() and time.monotonic() < end:
            time.sleep(0.05)
        return self.stopped()

    def wait(self):
        while not self.sleep(3600):
            pass


def stdin_is_pipe():
    try:
        mode = os.fstat(0).st_mode
    except OSError:
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode)


def open_session(endpoint, listen):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def wait_for_peer(session, seconds=10.0):
    """Until a peer is connected (`seconds` at most), then a moment for declarations to travel."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if session.info.peers_zid() or session.info.routers_zid():
            time.sleep(0.3)
            return True
        time.sleep(0.05)
    return False


class Counts:
    """The JSON summary, updated from Zenoh's callback threads."""

    def __init__(self, **fields):
        self.lock = threading.Lock()
        self.fields = fields

    def add(self, name, n=1):
        with self.lock:
            self.fields[name] += n

    def append(self, name, v):
        with self.lock:
            self.fields[name].append(v)

    def set(self, name, v):
        with self.lock:
            self.fields[name] = v

    def get(self, name):
        with self.lock:
            return self.fields[name]

    def json(self):
        with self.lock:
            return json.dumps(self.fields)


def payload_of(query):
    p = query.payload
    return b"" if p is None else p.to_bytes()


def file_path(prefix, key):
    """(sequence, path) of a file query's key `PREFIX/dataset/file/<sequence>/<path>`, or None."""
    head = f"{prefix}/dataset/file/"
    if not key.startswith(head) or "/" not in key[len(head) :]:
        return None
    sequence, path = key[len(head) :].split("/", 1)
    return sequence, path


def serve_list(session, prefix, entries, counts):
    key = f"{prefix}/dataset/list"

    def on_query(query):
        with counts.lock:
            msgs = [encode_entry(e) for e in entries]
        for m in msgs:
            try:
                query.reply(key, m)
                counts.add("list_replies")
            except Exception as e:  # reported in the summary
                counts.append("errors", f"list reply: {e!r}")
        counts.add("list_answers")

    return session.declare_queryable(key, on_query)


def run_announce(session, prefix, names, opts, stop):
    counts = Counts(puts=0, put_errors=[], list_answers=0, list_replies=0, file_answers=0, errors=[])
    entries = [entry(opts["store"], n, opts["robot"], f"/nonexistent/rogue/{n}") for n in names]

    def on_file(query):
        key = str(query.key_expr)
        fp = file_path(prefix, key)
        body = INDEX_TXT if fp is not None and fp[1].endswith("cam0.txt") else b""
        try:
            query.reply(query.key_expr, body)
            counts.add("file_answers")
        except Exception as e:
            counts.append("errors", f"file reply on {key}: {e!r}")

    decls = [serve_list(session, prefix, entries, counts), session.declare_queryable(f"{prefix}/dataset/file/**", on_file)]
    print("ready", flush=True)
    refused = set()
    while not stop.stopped():
        for e in entries:
            key = f"{prefix}/dataset/new/{e['sequence']}"
            try:
                session.put(key, encode_entry(e))
                counts.add("puts")
            except Exception as err:
                if key not in refused:
                    refused.add(key)
                    counts.append("put_errors", {"name": e["sequence"], "key": key, "error": str(err)})
        stop.sleep(PERIOD_S)
    return decls, counts


def run_upload(session, prefix, mode, capture, stop):
    """Modes done, need, refuse and capture: a queryable on every robot's upload key."""
    counts = Counts(queries=0, answered=0, offers_seen=[], requests=[], decode_errors=0, errors=[])
    claim = threading.Lock()
    if mode == "capture":
        counts.fields.update(captured=False, sequence=None)

    def on_query(query):
        data = payload_of(query)
        req = decode_request(data)
        counts.add("queries")
        if len(counts.get("requests")) < MAX_LISTED:
            counts.append("requests", {k: req.get(k) for k in ("kind", "robot", "sequence", "error")})
        if "error" in req:
            counts.add("decode_errors")
        if req.get("kind") == "Offer" and "sequence" in req:
            counts.append("offers_seen", req["sequence"])
        if mode == "capture":
            if req.get("kind") == "Offer" and claim.acquire(blocking=False):  # the first offer only
                tmp = f"{capture}.tmp{os.getpid()}"
                try:
                    with open(tmp, "wb") as f:
                        f.write(data)
                    os.replace(tmp, capture)  # whole, for a reader polling for it
                    counts.set("sequence", req.get("sequence"))
                    counts.set("captured", True)
                except OSError as e:
                    counts.append("errors", f"capture: {e!r}")
            return
        nonce = req.get("nonce", bytes(16))
        try:
            query.reply(query.key_expr, encode_answer(nonce, rogue_reply(mode, req)))
            counts.add("answered")
        except Exception as e:
            counts.append("errors", f"reply: {e!r}")

    decls = [session.declare_queryable(f"{prefix}/dataset/upload/*", on_query)]
    print("ready", flush=True)
    stop.wait()
    return decls, counts


def run_impersonate(session, prefix, sequence, folder, opts, stop):
    counts = Counts(puts=0, put_errors=[], list_answers=0, list_replies=0, file_answers=0, file_queries=0,
                    file_refused=[], errors=[])
    root = os.path.realpath(folder)
    files = [os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs]
    sizes = [os.path.getsize(f) for f in files if not os.path.islink(f)]
    pngs = sum(f.endswith(".png") for _, _, fs in os.walk(root) for f in fs)
    entries = [entry(opts["store"], sequence, opts["robot"], root, frames=pngs or 10, size=sum(sizes))]

    def on_file(query):
        key = str(query.key_expr)
        counts.add("file_queries")
        fp = file_path(prefix, key)
        if fp is None or fp[0] != sequence:
            return
        path = fp[1]
        full = os.path.realpath(os.path.join(root, path))
        if ".." in path or not full.startswith(root + os.sep) or not os.path.isfile(full):
            counts.append("file_refused", path)
            return
        with open(full, "rb") as f:
            body = f.read()
        try:
            query.reply(query.key_expr, body)
            counts.add("file_answers")
        except Exception as e:
            counts.append("errors", f"file reply on {key}: {e!r}")

    decls = [serve_list(session, prefix, entries, counts), session.declare_queryable(f"{prefix}/dataset/file/**", on_file)]
    print("ready", flush=True)
    key = f"{prefix}/dataset/new/{sequence}"
    while not stop.stopped():
        try:
            session.put(key, encode_entry(entries[0]))
            counts.add("puts")
        except Exception as err:
            if not counts.get("put_errors"):
                counts.append("put_errors", {"name": sequence, "key": key, "error": str(err)})
        stop.sleep(PERIOD_S)
    return decls, counts


def run_replay(session, prefix, file, robot):
    import zenoh

    with open(file, "rb") as f:
        data = f.read()
    sent = decode_request(data)
    key = f"{prefix}/dataset/upload/{robot}"
    print("ready", flush=True)
    querier = session.declare_querier(key)
    end = time.monotonic() + 10.0
    matched = False
    while time.monotonic() < end:
        m = querier.matching_status
        matched = bool(getattr(m, "matching", m))
        if matched:
            break
        time.sleep(0.05)
    querier.undeclare()
    replies = []
    for reply in session.get(key, payload=data, consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0):
        if reply.ok is None:
            replies.append({"kind": "error", "error": reply.err.payload.to_bytes().decode("utf-8", "replace")})
            continue
        try:
            a = decode_answer(reply.ok.payload.to_bytes())
        except (ValueError, UnicodeDecodeError) as e:
            replies.append({"kind": "undecodable", "error": str(e)})
            continue
        row = {
            "kind": a["kind"],
            "reason": a.get("reason"),
            "retry": a.get("retry"),
            "missing": len(a.get("missing", [])),
            "sequence": a.get("sequence"),
            "frames": a.get("frames"),
            "nonce_matches": a["nonce"] == sent.get("nonce"),
            "signature_len": len(a["signature"]),
            "key": str(reply.ok.key_expr),
        }
        replies.append(row)
    return {"replies": replies, "matched": matched, "sent": {k: sent.get(k) for k in ("kind", "robot", "sequence", "error")}}


def selftest():
    nonce = rand(16)
    for reply in (
        {"kind": "Need", "missing": [rand(32), rand(32)]},
        {"kind": "Stored", "hash": rand(32)},
        {"kind": "Done", "sequence": "seq-1", "frames": 300},
        {"kind": "Pending", "sequence": "seq-1"},
        {"kind": "Refused", "reason": "rogue ü", "retry": True},
    ):
        sig = rand(SIGNATURE_LEN)
        a = decode_answer(encode_answer(nonce, reply, sig))
        assert a.pop("nonce") == nonce and a.pop("signature") == sig, a
        assert a == reply, (a, reply)
    e = entry("rogue", "seq-1", "robot1", "/x/seq-1", frames=70_000, size=5 << 32)
    e["policy_version"] = None
    assert decode_entry(encode_entry(e)) == e
    e["policy_version"] = 1 << 40
    assert decode_entry(encode_entry(e)) == e
    m = {
        "robot": "robot1", "sequence": "seq-1", "collected_unix_ms": now_ms(), "policy_version": 3,
        "brightness": [0.1, 0.9], "brackets": 4, "width": 640, "height": 480, "bits": 8, "chunk_size": 1 << 20,
        "files": [{"path": "cam0.txt", "size": 9, "chunks": [rand(32)]}, {"path": "cam0/00000000.png", "size": 3 << 20,
                  "chunks": [rand(32) for _ in range(3)]}],
    }
    offer = {"kind": "Offer", "manifest": m, "nonce": rand(16), "expires_unix_ms": now_ms() + 60_000, "signature": rand(64)}
    r = decode_request(encode_request(nonce, offer))
    assert "error" not in r and r["nonce"] == nonce and r["manifest"] == m and r["sequence"] == "seq-1", r
    chunk = {"kind": "Chunk", "robot": "robot1", "sequence": "seq-1", "hash": rand(32), "bytes": rand(300)}
    r = decode_request(encode_request(nonce, chunk))
    assert "error" not in r and r["bytes"] == chunk["bytes"] and r["hash"] == chunk["hash"], r
    r = decode_request(encode_request(nonce, {"kind": "Commit", "robot": "robot1", "sequence": "seq-1"}))
    assert r == {"nonce": nonce, "kind": "Commit", "robot": "robot1", "sequence": "seq-1"}, r
    cut = decode_request(encode_header(KIND_UPLOAD, encode_request(nonce, offer)[HEADER:40]))
    assert "error" in cut and cut["nonce"] == nonce and cut["kind"] == "Offer", cut
    for n in (0, 250, 251, 65535, 65536, (1 << 32) - 1, 1 << 32, (1 << 64) - 1):
        assert Reader(varint(n)).varint() == n, n
    assert varint(250) == b"\xfa" and varint(251) == b"\xfb\xfb\x00" and varint(1 << 16) == b"\xfc\x00\x00\x01\x00"
    assert encode_header(KIND_DATASET, b"ab") == b"EXPO\x05\x00\x0a\x00\x02\x00\x00\x00ab"
    for bad in (b"EXPO\x04\x00\x09\x00\x00\x00\x00\x00", b"EXPA\x05\x00\x09\x00\x00\x00\x00\x00", b"EXPO\x05\x00\x09\x00\x01\x00\x00\x00"):
        try:
            decode_header(bad, KIND_UPLOAD_REPLY)
            raise AssertionError(f"{bad!r} decoded")
        except ValueError:
            pass
    print("ok", flush=True)


def parse(argv):
    """(options, positionals): options --listen, --ignore-stdin, --seconds S, --store NAME, --robot NAME
    anywhere; `--` ends them."""
    opts = {"listen": False, "ignore_stdin": False, "seconds": None, "store": "rogue", "robot": "robot1"}
    rest, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            rest += argv[i + 1 :]
            break
        if a in ("--listen", "--ignore-stdin"):
            opts[a[2:].replace("-", "_")] = True
        elif a in ("--seconds", "--store", "--robot") and i + 1 < len(argv):
            opts[a[2:]] = float(argv[i + 1]) if a == "--seconds" else argv[i + 1]
            i += 1
        else:
            rest.append(a)
        i += 1
    return opts, rest


ARGS = {"announce": (1, None), "done": (0, 0), "need": (0, 0), "refuse": (0, 0), "capture": (1, 1), "replay": (2, 2),
        "impersonate": (2, 2)}


def main():
    opts, pos = parse(sys.argv[1:])
    if pos[:1] == ["selftest"] or pos[2:3] == ["selftest"]:
        selftest()
        return
    if len(pos) < 3 or pos[2] not in ARGS:
        sys.exit(__doc__)
    endpoint, prefix, mode, args = pos[0], pos[1].rstrip("/"), pos[2], pos[3:]
    lo, hi = ARGS[mode]
    if len(args) < lo or (hi is not None and len(args) > hi):
        want = f"at least {lo}" if hi is None else f"exactly {lo}" if lo == hi else f"{lo} to {hi}"
        sys.exit(f"{mode}: {want} arguments, got {len(args)}\n\n{__doc__}")
    stop = Stop(opts["seconds"], not opts["ignore_stdin"])
    session = open_session(endpoint, opts["listen"])
    if not opts["listen"]:
        wait_for_peer(session)
    decls = []
    if mode == "replay":
        summary = run_replay(session, prefix, args[0], args[1])
    else:
        if mode == "announce":
            decls, counts = run_announce(session, prefix, args, opts, stop)
        elif mode == "impersonate":
            decls, counts = run_impersonate(session, prefix, args[0], args[1], opts, stop)
        else:
            decls, counts = run_upload(session, prefix, mode, args[0] if mode == "capture" else None, stop)
        for d in decls:
            try:
                d.undeclare()
            except Exception:
                pass
        summary = json.loads(counts.json())
    print(json.dumps(summary), flush=True)
    try:
        session.close()
    except Exception:
        pass


if __name__ == "__main__":
    main()
