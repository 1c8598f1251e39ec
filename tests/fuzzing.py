"""The fuzzing harness: hostile input drawn from a seed, run through `vprdb`, checked against the rules every
run keeps. Used by tests/test_fuzz.py (a short budget, in this process) and benchmarks/fuzz.py (a long
one, each case in a fresh process).

The rules (`problems` lists each one a run broke):
- the exit code is 0, 1, 2 or 130;
- a failed run ends with exactly one line "error: ...", a successful one has none; no traceback, no
  "internal error" (the last-resort handler's words for a bug);
- no run takes longer than its bound;
- after every run that may write: the places committed before are all there, unchanged, the map holds
  only whole places, and its utility equals a batch recompute (`vprdb utility --recompute --check`).

Every case is a pure function of its seed, so a finding is replayed with `--seed`.
"""

from __future__ import annotations

import csv
import io
import os
import random
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import duckdb
import numpy as np

EXIT_CODES = frozenset({0, 1, 2, 130})
# What a library's own logging or Python's warnings look like: lines beside vprdb's one line.
FOREIGN_LOG_SIGNS = (
    "[ERROR:",
    "[ WARN:",
    "Warning: ",
    "warnings.warn",
    "Exception ignored",
    "libpng ",
    "Corrupt JPEG",
    "Premature end of JPEG",
    "TIFFRead",
)
# How vprdb's own stderr lines about one input start.
VPRDB_LINE_STARTS = ("skipped ", "error: ")
REPO = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------------------------------ the rules


@dataclass
class Run:
    """What one `vprdb` run did."""

    argv: list[str]
    code: int
    stdout: str
    stderr: str
    seconds: float
    timed_out: bool = False


def output_problems(run: Run, bound_s: float) -> list[str]:
    problems = []
    if run.timed_out or run.seconds > bound_s:
        problems.append(f"ran {run.seconds:.0f} s, past its bound of {bound_s:.0f} s")
    # Ctrl-C before the interpreter has set up its handler (a loaded machine takes a while to start
    # it) or as it shuts down ends the process by the signal itself, which a shell reports as 130 too
    if run.code not in EXIT_CODES and run.code != -signal.SIGINT:
        problems.append(f"exit code {run.code}")
    if "Traceback (most recent call last)" in run.stderr:
        problems.append("a traceback on stderr")
    if "internal error" in run.stderr:
        problems.append("an internal error: " + _line_with(run.stderr, "internal error"))
    lines = [line for line in run.stderr.strip().splitlines() if line.strip()]
    # vprdb's own lines may quote a decoder's reason ("skipped a.jpg: cannot decode PNG data (libpng
    # error: ...)"); a library's own line starts with what the library writes
    noise = [
        line
        for line in lines
        if not line.startswith(VPRDB_LINE_STARTS) and any(sign in line for sign in FOREIGN_LOG_SIGNS)
    ]
    if noise:
        problems.append(f"another library's log line on stderr: {noise[0][:200]}")
    errors = [line for line in lines if line.startswith("error:")]
    checked = any("max relative difference" in line for line in lines)  # utility --check's own verdict
    if run.code in (1, 2) and not checked and (len(errors) != 1 or lines[-1] != errors[0]):
        problems.append(f"exit {run.code} without one closing error line: {lines[-3:]}")
    if run.code == 0 and errors:
        problems.append(f"an error line on success: {errors[0]}")
    return problems


def _line_with(text: str, needle: str) -> str:
    return next(line for line in text.splitlines() if needle in line)[:300]


def snapshot(target: str) -> dict[int, tuple]:
    """Each committed place: its traverse, bytes digest, image digest (what must never change)."""
    conn = duckdb.connect(target, read_only=True)
    try:
        rows = conn.execute(
            "SELECT p.id, t.name, p.sha256, md5(p.image), md5(p.vlad) FROM places p "
            "JOIN traverses t ON t.id = p.traverse_id"
        ).fetchall()
    finally:
        conn.close()
    return {r[0]: r[1:] for r in rows}


def map_state_problems(target: str, before: dict[int, tuple]) -> list[str]:
    """The map after a run that may have written to it: whole, consistent, nothing committed lost."""
    from mapcheck import map_problems, recompute_gap

    try:
        after = snapshot(target)
    except duckdb.Error as e:
        return [f"the map no longer opens ({str(e).splitlines()[0]})"]
    problems = []
    lost = [pid for pid in before if pid not in after]
    changed = [pid for pid in before if pid in after and after[pid] != before[pid]]
    if lost:
        problems.append(f"{len(lost)} committed places lost")
    if changed:
        problems.append(f"{len(changed)} committed places changed")
    problems += map_problems(target)
    gap = recompute_gap(target)
    if not gap < 1e-9:
        problems.append(f"utility differs from a batch recompute by {gap:.1e}")
    return problems


# ------------------------------------------------------------------------------------------ runners


class Timeout(Exception):
    pass


def run_in_process(argv: list[str], stdin: str | None = None, bound_s: float = 60.0) -> Run:
    """`vprdb ARGV` through click's test runner, a SIGALRM as the hang bound (main thread only)."""
    from typer.testing import CliRunner

    from vprdb.cli import app

    def expire(*_):
        raise Timeout

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, bound_s * 2)
    start = time.perf_counter()
    try:
        data = None if stdin is None else stdin.encode("utf-8", "surrogateescape")
        result = CliRunner().invoke(app, argv, input=data, env={"COLUMNS": "400"})
    except Timeout:
        return Run(argv, -1, "", "", time.perf_counter() - start, timed_out=True)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    seconds = time.perf_counter() - start
    stderr = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        if isinstance(result.exception, Timeout):
            return Run(argv, -1, "", "", seconds, timed_out=True)
        stderr += "\nTraceback (most recent call last): " + repr(result.exception)
    return Run(argv, result.exit_code, result.stdout, stderr, seconds)


def run_process(argv: list[str], stdin: str | None = None, bound_s: float = 120.0, interrupt_s=None) -> Run:
    """`vprdb ARGV` in a fresh process, killed past its bound; `interrupt_s` sends Ctrl-C that late."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "COLUMNS": "400"}
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "vprdb", *argv],
        stdin=subprocess.PIPE if stdin is not None else subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
        env=env,
    )
    timed_out = False
    try:
        if interrupt_s is not None:
            time.sleep(interrupt_s)
            proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(
            None if stdin is None else stdin.encode("utf-8", "surrogateescape"), timeout=bound_s * 2
        )
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        timed_out = True
    seconds = time.perf_counter() - start
    decode = lambda b: b.decode("utf-8", "replace")  # noqa: E731
    return Run(argv, proc.returncode, decode(out), decode(err), seconds, timed_out)


# ---------------------------------------------------------------------------------------- generators

NUMBERS = ["0", "-1", "1", "2", "-0", "3.5", "nan", "inf", "-inf", "1e308", "1e-320", "2147483648"]
NUMBERS += ["9223372036854775808", "-9223372036854775809", "", " ", "abc", "0x10", "1_000", "\u0661"]
NAME_PIECES = ["a", "frame", "[red]", "[/x]", "[bold", "]", "\x1b[31m", "\x07", "\t", "\u202e", ":smile:"]
NAME_PIECES += [" ", "..", "%s", "{0}", "\\", "'", '"', ",", ";", "é", "日本", "\U0001f600", "$(id)", "`"]


def hostile_name(rng: random.Random, ext: str = ".jpg", nul: bool = False, newline: bool = False) -> str:
    pieces = [rng.choice(NAME_PIECES) for _ in range(rng.randint(1, 5))]
    if nul and rng.random() < 0.3:
        pieces.insert(rng.randrange(len(pieces) + 1), "\x00")
    if newline and rng.random() < 0.2:
        pieces.insert(rng.randrange(len(pieces) + 1), "\n")
    if rng.random() < 0.15:
        pieces.append(os.fsdecode(bytes([rng.randint(0x80, 0xFF)])))  # a byte that is not UTF-8
    if rng.random() < 0.05:
        pieces.append("x" * 300)  # longer than a file name may be
    name = "".join(pieces).replace("/", "_")
    return name + (ext if rng.random() < 0.9 else rng.choice([".png", ".JPG", ".txt", ""]))


def safe_file_name(name: str) -> str | None:
    """`name` if the file system can hold it (no NUL, no slash, not too long), else None."""
    if "\x00" in name or "/" in name or len(os.fsencode(name)) > 255 or name in (".", ".."):
        return None
    return name


def base_images(rng: random.Random) -> dict[str, bytes]:
    h, w = rng.choice([(8, 8), (48, 64), (240, 320)])
    pixels = cv2.resize(rng_image(rng, 4, 4), (w, h), interpolation=cv2.INTER_NEAREST)
    out = {}
    for ext in (".jpg", ".png", ".bmp", ".tiff", ".webp"):
        ok, buf = cv2.imencode(ext, pixels)
        if ok:
            out[ext] = buf.tobytes()
    return out


def rng_image(rng: random.Random, h: int, w: int) -> np.ndarray:
    return np.frombuffer(rng.randbytes(h * w * 3), np.uint8).reshape(h, w, 3).copy()


def hostile_image(rng: random.Random) -> bytes:
    images = base_images(rng)
    data = bytearray(images[rng.choice(sorted(images))])
    how = rng.randrange(8)
    if how == 0:
        return bytes(data)  # a good one
    if how == 1:
        return bytes(data[: rng.randrange(len(data))])
    if how == 2:
        for _ in range(rng.randint(1, 20)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        return bytes(data)
    if how == 3:
        return rng.randbytes(rng.randrange(2000))
    if how == 4:
        return b"" if rng.random() < 0.5 else b"path,x,y\nnot an image\n"
    if how == 5:  # a header that declares a huge or an empty image
        return png_header(rng.choice([0, 1, 70000, 2**31 - 1]), rng.choice([0, 1, 70000]))
    if how == 6:
        return bytes(data[:12]) + rng.randbytes(rng.randrange(64))
    return bytes(data) + rng.randbytes(rng.randrange(5000))  # trailing garbage


def png_header(width: int, height: int) -> bytes:
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return (
            struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + chunk(b"IEND", b"")
    )


def hostile_value(rng: random.Random) -> str:
    choice = rng.random()
    if choice < 0.6:
        return rng.choice(NUMBERS)
    if choice < 0.8:
        return repr(rng.uniform(-1e6, 1e6))
    return str(rng.randint(-(2**70), 2**70))


def hostile_cell(rng: random.Random, kind: str) -> str:
    r = rng.random()
    if kind == "number":
        if r < 0.6:
            return repr(rng.uniform(-100, 100))
        return rng.choice(NUMBERS + ["1e400", "48.1", "200", "-91"])
    if kind == "time":
        return rng.choice(
            ["0", "1700000000", "2024-05-01T12:00:00", "2024-13-45", "nan", "", "-1e300", "now"]
        )
    return rng.choice(["", " ", "\x00", "x"])


def hostile_csv(rng: random.Random, names: list[str], first: str) -> str:
    """A manifest or a ground truth: well-formed or not, with hostile cells and hostile quoting."""
    columns = [first]
    if rng.random() < 0.8:
        columns += rng.choice(
            [["x", "y"], ["lat", "lon"], ["x"], ["latitude", "longitude"], ["x", "y", "lat", "lon"]]
        )
    if rng.random() < 0.4:
        columns.append(rng.choice(["timestamp", "reference_index", "note", first]))
    out = io.StringIO()
    writer = csv.writer(out, quoting=rng.choice([csv.QUOTE_MINIMAL, csv.QUOTE_ALL, csv.QUOTE_NONNUMERIC]))
    if rng.random() < 0.95:
        writer.writerow(columns)
    for _ in range(rng.randint(0, 8)):
        row = []
        for col in columns:
            if col in (first,):
                row.append(rng.choice(names) if names and rng.random() < 0.8 else hostile_name(rng, nul=True))
            elif col == "timestamp":
                row.append(hostile_cell(rng, "time"))
            elif col == "reference_index":
                row.append(rng.choice(["0", "1", "2", "-1", "abc", "1.5", "", "99999999999999999999"]))
            else:
                row.append(hostile_cell(rng, "number"))
        if rng.random() < 0.1:
            row = row[: rng.randrange(len(row) + 1)]
        if rng.random() < 0.1:
            row += ["extra"] * rng.randint(1, 3)
        writer.writerow(row)
    text = out.getvalue()
    if rng.random() < 0.2:  # a quote opened and not closed
        at = rng.randrange(len(text) + 1)
        text = text[:at] + '"' + text[at:]
    if rng.random() < 0.1:
        text = "\ufeff" + text
    if rng.random() < 0.1:
        text = text.replace("\r\n", "\n").replace("\n", rng.choice(["\r", "\r\n", "\n\n"]))
    return text


# ------------------------------------------------------------------------------------- map damage


def damage_map(rng: random.Random, path: Path) -> str:
    """Damage the map file in place, in one of several ways; returns what was done."""
    how = rng.randrange(6)
    if how == 0:
        size = path.stat().st_size
        cut = rng.randrange(size)
        with path.open("r+b") as f:
            f.truncate(cut)
        return f"cut to {cut} of {size} bytes"
    if how == 1:
        data = bytearray(path.read_bytes())
        for _ in range(rng.randint(1, 50)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(data))
        return "bytes flipped"
    edits = [
        "UPDATE map_meta SET settings = '{}'".format(rng.choice(["", "{", "[]", "null", "1", '{"x": 1}'])),
        "UPDATE map_meta SET settings = replace(settings, ': 16', ': {}')".format(
            rng.choice(["8", "32", "0", "-1"])
        ),
        "UPDATE map_meta SET settings = replace(settings, '\"frames\"', '\"{}\"')".format(
            rng.choice(["metres", "x", ""])
        ),
        "UPDATE map_meta SET settings = replace(settings, '2.0', '{}')".format(
            rng.choice(["NaN", "-1", "1e999", '"two"', "null"])
        ),
        "UPDATE map_meta SET es_sum = '{}'::BLOB".format(rng.choice(["", "abc", "12345678"])),
        "UPDATE map_meta SET vocabulary = 'abc'::BLOB",
        "UPDATE map_meta SET vocab_dim = {}".format(rng.choice(["0", "-5", "1", "NULL"])),
        "UPDATE map_meta SET model_versions = 'not json'",
        "UPDATE places SET vlad = 'abc'::BLOB WHERE id = (SELECT min(id) FROM places)",
        "UPDATE places SET assignment = 'abc'::BLOB WHERE id = (SELECT min(id) FROM places)",
        "UPDATE places SET image = 'not a jpeg'::BLOB WHERE id = (SELECT min(id) FROM places)",
        "UPDATE places SET assign_h = 9999 WHERE id = (SELECT min(id) FROM places)",
        "UPDATE place_clusters SET residual = 'ab'::BLOB WHERE cluster = 3",
        "UPDATE place_clusters SET ps_sum = 'NaN'::DOUBLE WHERE cluster = 2",
        "UPDATE keypoints SET xy = 'abc'::BLOB",
        "UPDATE keypoints SET count = count + 1",
        "UPDATE keypoints SET dim = 7",
        "DELETE FROM place_clusters WHERE cluster = 5",
        "DELETE FROM keypoints WHERE cluster = 1",
        "DELETE FROM map_meta",
        "UPDATE alembic_version SET version_num = '{}'".format(rng.choice(["0000", "9999", "abc"])),
        "DELETE FROM alembic_version",
        "DROP TABLE {}".format(rng.choice(["keypoints", "place_clusters", "traverses"])),
        "UPDATE places SET seq_index = -5",
        "UPDATE places SET x = 'NaN'::DOUBLE",
        "UPDATE traverses SET name = 'x\x1b[31m[/bold]'",
    ]
    statements = rng.sample(edits, rng.randint(1, 3))
    conn = duckdb.connect(str(path))
    done = []
    try:
        for statement in statements:
            try:
                conn.execute(statement)
                done.append(statement)
            except duckdb.Error:
                pass  # a constraint refused it: the map keeps what it could
    finally:
        conn.close()
    return "; ".join(done) or "no edit held"


# ------------------------------------------------------------------------------------------- cases


@dataclass
class Case:
    """One run to make: its argv, stdin, and whether it may write to `map` (then the map is checked)."""

    name: str
    argv: list[str]
    stdin: str | None = None
    writes: Path | None = None
    creates: Path | None = None  # a map the run may make: whole if it is there
    keeps: Path | None = None  # a file the run must leave as it was
    bound_s: float = 60.0
    interrupt_s: float | None = None
    notes: str = ""


@dataclass
class World:
    """The files a run of cases shares: a good map to copy, a route of good frames."""

    root: Path
    good_map: Path
    route: Path
    frames: list[Path] = field(default_factory=list)

    def fresh_map(self, name: str) -> Path:
        target = self.root / name
        shutil.copy(self.good_map, target)
        return target


def number_case(rng: random.Random, world: World, i: int) -> Case:
    """A command with a hostile value for one of its numeric options, against a good map or nothing."""
    target = str(world.fresh_map(f"n{i}.vprdb")) if rng.random() < 0.5 else str(world.root / f"none{i}.vprdb")
    frame = str(world.frames[0])
    options = {
        "init": (
            ["init", str(world.root / f"new{i}.vprdb")],
            ["--radius", "--max-keypoints", "--clusters", "--utility-refresh"],
        ),
        "query": (
            ["query", target, frame],
            [
                "--top-c",
                "--top-x",
                "--threads",
                "--every",
                "--max-speed",
                "--jump-probability",
                "--trust-mass",
                "--reset-every",
                "--view-port",
                "--soft-power",
            ],
        ),
        "ingest": (
            ["ingest", target, frame, "--traverse", "t", "--frame-positions"],
            ["--every", "--batch-size"],
        ),
        "eval": (
            ["eval", target, frame, "--gt", frame],
            ["--tolerance", "--top-c", "--every", "--max-speed"],
        ),
        "compact": (["compact", target, "--dry-run"], ["--top-x", "--batch-size"]),
        "utility": (["utility", target], ["--places"]),
        "render": (["render", target, "--out", str(world.root / f"r{i}.png"), "--force"], ["--place"]),
        "serve": (["serve", str(world.root / "none.vprdb")], ["--port"]),  # a good port would serve on
    }
    command = rng.choice(sorted(options))
    base, opts = options[command]
    argv = list(base)
    for opt in rng.sample(opts, rng.randint(1, min(2, len(opts)))):
        argv += [opt, hostile_value(rng)]
    if command == "render" and "--place" not in argv:
        argv += ["--place", hostile_value(rng)]
    if command in ("query", "eval") and ("--reset-every" in argv or "--max-speed" in argv):
        argv.append("--sequence")
    if command == "query" and "--view-port" in argv:
        argv.append("--view")
    writes = Path(target) if command in ("ingest", "compact") and Path(target).exists() else None
    return Case(f"numbers/{command}", argv, writes=writes)


def damaged_map_case(rng: random.Random, world: World, i: int) -> list[Case]:
    """A map damaged one way, then read by the commands that read maps (each must say so, or work)."""
    target = world.fresh_map(f"d{i}.vprdb")
    what = damage_map(rng, target)
    frame = str(world.frames[0])
    commands = [
        ["info", str(target)],
        ["info", str(target), "--json"],
        ["utility", str(target), "--recompute", "--check"],
        ["copy", str(target), str(world.root / f"d{i}-copy.vprdb")],
        ["compact", str(target), "--dry-run"],
        ["render", str(target), "--place", "1", "--out", str(world.root / f"d{i}.png"), "--force"],
        ["db", "upgrade", str(target)],
        ["query", str(target), frame],
        ["ingest", str(target), frame, "--traverse", "again", "--frame-positions"],
    ]
    copy = world.root / f"d{i}-copy.vprdb"
    return [
        Case(f"damaged/{argv[0]}", argv, creates=copy if argv[0] == "copy" else None, notes=what)
        for argv in commands
    ]


def source_case(rng: random.Random, world: World, i: int) -> Case:
    """Hostile files, names, manifests and stdin lines, ingested into or queried against a good map."""
    folder = world.root / f"src{i}"
    folder.mkdir()
    names = []
    for j in range(rng.randint(1, 6)):
        name = safe_file_name(hostile_name(rng))
        if name is None or name in names:
            continue
        data = world.frames[j % len(world.frames)].read_bytes() if rng.random() < 0.5 else hostile_image(rng)
        try:
            (folder / name).write_bytes(data)
        except OSError:
            continue
        names.append(name)
    if rng.random() < 0.3 and names:
        os.symlink(rng.choice(["missing.jpg", names[0]]), folder / f"link{j}.jpg")
    if rng.random() < 0.2:
        os.symlink(f"self{i}.jpg", folder / f"self{i}.jpg")
    kind = rng.choice(["folder", "manifest", "stdin", "glob"])
    stdin = None
    if kind == "folder":
        source = str(folder)
    elif kind == "glob":
        source = str(folder / rng.choice(["*.jpg", "**/*", "[a-z]*", "*[*"]))
    elif kind == "manifest":
        (folder / "m.csv").write_text(
            hostile_csv(rng, names, "path"), encoding="utf-8", errors="surrogateescape"
        )
        source = str(folder / "m.csv")
    else:
        lines = [str(folder / n) for n in names] + [hostile_name(rng, nul=True) for _ in range(2)]
        rng.shuffle(lines)
        stdin = "\n".join(lines) + "\n"
        source = "-"
    target = world.fresh_map(f"s{i}.vprdb")
    if rng.random() < 0.5:
        traverse = hostile_name(rng, ext="", newline=True).replace("\x00", "")
        return Case(
            f"sources/ingest-{kind}",
            [
                "ingest",
                str(target),
                source,
                "--traverse",
                traverse or "t",
                "--frame-positions",
                "--allow-outside",
            ],
            stdin=stdin,
            writes=target,
        )
    return Case(f"sources/query-{kind}", ["query", str(target), source, "--top"], stdin=stdin)


# Live sources that cannot open here (no camera, nothing listening), in the spellings a user might try
LIVE_SPECS = [
    "camera:0",
    "camera:99",
    "camera:-1",
    "camera:",
    "camera:99999999999999999999",
    "/dev/video99",
    "/dev/video",
    "rtsp://127.0.0.1:9/none",
    "rtsps://127.0.0.1:99999/x",
    "http://127.0.0.1:9/video.mjpg",
    "https://user:pa ss@127.0.0.1:9/x",
    "HTTP://127.0.0.1:9/\udcff",
    "rtsp://",
    "http://[::1",
]


def live_case(rng: random.Random, world: World, i: int) -> Case:
    """A query of a camera or stream that is not there, or with options that do not fit a live source."""
    spec = rng.choice([*LIVE_SPECS, str(world.frames[0]), str(world.route)])
    argv = ["query", str(world.good_map), spec]
    if spec in (str(world.frames[0]), str(world.route)):
        argv.append("--live")  # an image or a folder played live: refused, not localized
    for option in rng.sample(["--live", "--live-fps", "--every", "--follow"], rng.randint(0, 2)):
        argv += [option] if option in ("--live", "--follow") else [option, hostile_value(rng)]
    return Case("live/query", argv, bound_s=30.0)


def gt_case(rng: random.Random, world: World, i: int) -> Case:
    names = [f.name for f in world.frames]
    gt = world.root / f"gt{i}.csv"
    gt.write_text(hostile_csv(rng, names, "query_image"), encoding="utf-8", errors="surrogateescape")
    return Case(
        "eval/gt", ["eval", str(world.good_map), str(world.route), "--gt", str(gt), "--modes", "vanilla"]
    )


def eval_output_case(rng: random.Random, world: World, i: int) -> Case:
    """`vprdb eval` of a good map and ground truth with hostile output options: report folders that are
    files or cannot be made, counts and modes that do not fit, a traverse the map lacks, files to keep."""
    gt = world.root / f"good_gt{i}.csv"
    gt.write_text(
        "query_image,reference_index\n" + "".join(f"{f.name},{n}\n" for n, f in enumerate(world.frames))
    )
    blocker = world.root / f"file{i}"
    blocker.write_text("not a folder")
    kept = world.root / f"kept{i}.png"
    kept.write_bytes(b"someone's figure")
    places = {
        "dir": str(world.root / f"report{i}"),
        "file": str(blocker),
        "under a file": str(blocker / "report"),
        "hostile": str(world.root / (safe_file_name(hostile_name(rng, ext="")) or f"x{i}")),
    }
    argv = [
        "eval",
        str(world.good_map),
        str(world.route),
        "--gt",
        str(gt),
        "--modes",
        "vanilla",
        "--top-c",
        "2",
    ]
    if rng.random() < 0.7:
        argv += ["--report", places[rng.choice(sorted(places))]]
    for option in rng.sample(
        ["--report-count", "--report-mode", "--traverse", "--per-query-csv", "--pr-png"], 2
    ):
        if option == "--report-count":
            argv += [option, hostile_value(rng)]
        elif option == "--report-mode":
            argv += [option, rng.choice(["vanilla", "es+ps", "global", "", "[red]x", "es"])]
        elif option == "--traverse":
            argv += [option, rng.choice(["all", "day", "night", "", "ALL", "\x1b[31mday", "all,day"])]
        else:
            argv += [option, rng.choice([str(kept), str(blocker / "x.csv"), places["dir"] + ".out"])]
    if rng.random() < 0.3:
        argv.append("--force")
    keeps = None if "--force" in argv else kept
    return Case("eval/outputs", argv, keeps=keeps, notes=f"{len(world.frames)} frames")


def csv_findings(rng: random.Random, world: World) -> list[str]:
    """The table readers on hostile CSV text, in this process: only one-line VprdbErrors may leave."""
    from vprdb.errors import VprdbError
    from vprdb.evaluate import load_ground_truth
    from vprdb.sources import open_source

    found = []
    path = world.root / "table.csv"
    for first, read in (("path", lambda p: list(open_source(str(p)))), ("query_image", load_ground_truth)):
        text = hostile_csv(rng, [f.name for f in world.frames], first)
        path.write_text(text, encoding="utf-8", errors="surrogateescape")
        try:
            result = read(path)
        except VprdbError as e:
            if "\n" in str(e):
                found.append(f"{first} table: a message of several lines: {str(e)[:200]!r}")
            continue
        except Exception as e:  # a finding
            found.append(f"{first} table: {type(e).__name__}: {e} on {text[:200]!r}")
            continue
        for frame in result if isinstance(result, list) else []:
            if frame.error is not None and "\n" in frame.error:
                found.append(f"a frame error of several lines: {frame.error[:200]!r}")
    return found


def image_findings(rng: random.Random) -> list[str]:
    """The decoder on hostile bytes, in this process: only one-line BadFrameErrors may leave, fast."""
    from vprdb.errors import BadFrameError
    from vprdb.images import decode_image

    data = hostile_image(rng)
    start = time.perf_counter()
    try:
        image = decode_image(data, "x.jpg")
    except BadFrameError as e:
        if "\n" in str(e) or not str(e).startswith("x.jpg: "):
            return [f"decode: a bad message {str(e)[:200]!r}"]
        return []
    except Exception as e:
        return [f"decode: {type(e).__name__}: {e} on {data[:32]!r}... ({len(data)} bytes)"]
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        return [f"decode: an image of layout {image.dtype} {image.shape}"]
    if time.perf_counter() - start > 2.0:
        return [f"decode: took {time.perf_counter() - start:.1f} s for {len(data)} bytes"]
    return []


CASE_KINDS: dict[str, Callable] = {
    "numbers": number_case,
    "damaged": damaged_map_case,
    "sources": source_case,
    "gt": gt_case,
    "live": live_case,
    "eval-outputs": eval_output_case,
}


def check_case(case: Case, runner: Callable[..., Run]) -> list[str]:
    """Run one case and list every rule it broke, prefixed with what it was."""
    before = snapshot(str(case.writes)) if case.writes is not None else None
    kept = case.keeps.read_bytes() if case.keeps is not None else None
    kwargs = {"bound_s": case.bound_s}
    if case.interrupt_s is not None:
        kwargs["interrupt_s"] = case.interrupt_s
    run = runner(case.argv, case.stdin, **kwargs)
    problems = output_problems(run, case.bound_s)
    if before is not None and run.code != 130 and not run.timed_out:
        problems += map_state_problems(str(case.writes), before)
    if case.creates is not None and case.creates.exists():
        problems += map_state_problems(str(case.creates), {})
    if kept is not None and case.keeps.read_bytes() != kept:
        problems.append(f"{case.keeps.name} was overwritten without --force")
    shown = " ".join(repr(a) if any(c in a for c in " \x00\n") else a for a in case.argv)[:300]
    return [
        f"{case.name}: {p} [vprdb {shown}]{' (' + case.notes + ')' if case.notes else ''}" for p in problems
    ]
