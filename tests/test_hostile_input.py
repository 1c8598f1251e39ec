"""Hostile input at the edges a user (or an attacker) controls: text that is printed, paths read from
files and stdin, numbers and ports on the command line, URLs, CSV tables, image headers.

Each case writes its hostile input itself. What must hold: a one-line error naming the file or option and
the reason (or the frame skipped with one), the run going on where it can, no traceback, no hang, and
nothing written for a refused command.
"""

from __future__ import annotations

import os
import socket
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import run_cli
from framefiles import write
from mapcheck import SMALL, traverse_counts, write_traverses
from typer.testing import CliRunner

from vprdb.cli import app
from vprdb.cli.app import visible
from vprdb.errors import BadFrameError, VprdbError
from vprdb.evaluate import load_ground_truth
from vprdb.images import decode_image
from vprdb.sources import open_source
from vprdb.store import MapStore
from vprdb.store.engine import resolve

pytest_plugins = ["pgserver"]
pytestmark = pytest.mark.usefixtures("one_torch_thread")

ESC_NAME = "esc\x1b[31mred.jpg"


def cli(*args: str, input: str | None = None):
    """`vprdb ARGS` in this process: exit code, stderr lines; a traceback would surface as an exception."""
    result = CliRunner().invoke(app, list(args), input=input, env={"COLUMNS": "400"})
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stderr.strip().splitlines()


def one_error(lines: list[str]) -> str:
    """The run's error line; there must be exactly one, and it must be the last."""
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], lines
    assert "Traceback" not in "\n".join(lines)
    return errors[0]


@pytest.fixture(scope="module")
def route(tmp_path_factory) -> str:
    return write_traverses(tmp_path_factory.mktemp("route"), ["day"], frames=4)["day"]


@pytest.fixture(scope="module")
def tiny_map(route, tmp_path_factory) -> str:
    from vprdb.pipeline import Ingestor

    path = str(tmp_path_factory.mktemp("map") / "small.vprdb")
    with MapStore.create(path, SMALL) as store:
        Ingestor(store).run(open_source(route), "day")
    return path


# ---------------------------------------------------------------------------------- text that is printed


def test_control_characters_and_surrogates_are_shown_as_escapes():
    assert visible("a\x1b[31mb\x00c\rd\u202ee") == "a\\x1b[31mb\\x00c\\x0dd\\u202ee"
    assert visible(os.fsdecode(b"caf\xe9.jpg")) == "caf\\xe9.jpg"
    assert visible("line\nbreak\tkept", keep="\n\t") == "line\nbreak\tkept"


def test_brackets_esc_bytes_and_nul_bytes_in_a_manifest_are_shown_as_given_and_the_run_goes_on(
    tmp_path, route
):
    folder = tmp_path / "frames"
    good = sorted(Path(route).glob("*.jpg"))
    for i, src in enumerate(good[:2]):
        write(folder / f"good{i}.jpg", src.read_bytes())
    (folder / "[red]x.jpg").write_bytes(b"not an image, but named like one\n")
    (folder / ESC_NAME).write_bytes(b"")
    rows = ["path", "good0.jpg", "[/a]b.jpg", "[red]x.jpg", "a\x00b.jpg", ESC_NAME, "good1.jpg"]
    (folder / "manifest.csv").write_text("\n".join(rows) + "\n")
    target = str(tmp_path / "text.vprdb")
    MapStore.create(target, SMALL).close()

    for run in range(2):  # the second run meets the same rows: still no crash, the good frames known
        proc = run_cli("ingest", target, str(folder / "manifest.csv"), "--traverse", "[/x]")
        assert "Traceback" not in proc.stderr and "\x1b" not in proc.stderr
        skipped = [line for line in proc.stderr.splitlines() if line.startswith("skipped ")]
        assert skipped == [
            "skipped [/a]b.jpg: file not found",
            "skipped [red]x.jpg: not an image (looks like text)",
            "skipped a\\x00b.jpg: the path holds a NUL byte (no file can have that name)",
            "skipped esc\\x1b[31mred.jpg: empty file",
        ]
        done = "ingested 2, skipped 4, duplicates 0" if run == 0 else "ingested 0, skipped 4, duplicates 2"
        assert done in proc.stderr
    assert traverse_counts(target) == {"[/x]": 2}
    code, lines = cli("info", target)
    assert code == 0 and any("[/x]" in line for line in lines)  # a table cell, not a markup tag


def test_a_glob_with_brackets_that_matches_nothing_is_named_as_typed(tmp_path):
    pattern = str(tmp_path / "img" / "[xy]*.jpg")
    code, lines = cli("ingest", str(tmp_path / "m.vprdb"), pattern, "--traverse", "t")
    assert code == 1 and one_error(lines) == f"error: {pattern}: no image files match"
    assert not (tmp_path / "m.vprdb").exists()


def test_a_nul_byte_on_stdin_skips_that_line_and_the_stream_goes_on(tmp_path, tiny_map, route):
    frames = sorted(Path(route).glob("*.jpg"))
    lines = f"{frames[0]}\n{tmp_path}/a\x00b.jpg\n{frames[1]}\n"
    proc = run_cli("query", tiny_map, "-", input=lines)
    out = [line for line in proc.stdout.splitlines() if line]
    assert len(out) == 3 and '"error"' in out[1] and "NUL byte" in out[1]
    assert '"place"' in out[0] and '"place"' in out[2]
    assert "Traceback" not in proc.stderr


def test_a_nul_byte_in_a_stdin_line_is_a_frame_error(tmp_path):
    import io

    write(tmp_path / "a.jpg")
    frames = list(open_source("-", stdin=io.StringIO(f"{tmp_path}/a.jpg\nx\x00y.jpg\n")))
    assert [f.error for f in frames] == [None, "the path holds a NUL byte (no file can have that name)"]


# ------------------------------------------------------------------------------------------- symlinks


def test_looping_and_dangling_symlinks_in_a_folder_are_skipped_with_a_reason(tmp_path):
    write(tmp_path / "a.jpg", seed=1)
    write(tmp_path / "b.jpg", seed=2)
    os.symlink("loop.jpg", tmp_path / "loop.jpg")
    os.symlink("gone.jpg", tmp_path / "dangling.jpg")
    frames = {f.name: f.error for f in open_source(str(tmp_path))}
    assert frames == {
        "a.jpg": None,
        "b.jpg": None,
        "dangling.jpg": "dangling symbolic link (its target is missing)",
        "loop.jpg": "symbolic link loop (the link leads back to itself)",
    }
    globbed = {f.name: f.error for f in open_source(str(tmp_path / "*.jpg"))}
    assert globbed == frames


def test_a_recursive_glob_through_folder_links_that_loop_ends_and_lists_each_file_once(tmp_path):
    write(tmp_path / "sub" / "a.jpg")
    write(tmp_path / "b.jpg")
    for name in ("up", "up2", "up3"):  # three links to the parent: 3^40 paths for a plain glob
        os.symlink("..", tmp_path / "sub" / name)
    start = time.monotonic()
    names = sorted(f.name for f in open_source(str(tmp_path / "**" / "*.jpg")))
    assert time.monotonic() - start < 5
    assert names == ["a.jpg", "b.jpg"]


def test_a_source_that_is_a_dangling_link_is_one_line(tmp_path):
    os.symlink("nowhere", tmp_path / "frames")
    with pytest.raises(VprdbError, match="frames: no such file or folder"):
        open_source(str(tmp_path / "frames"))


# ---------------------------------------------------------------------------------------- pixel limit


def png_declaring(width: int, height: int) -> bytes:
    """A valid PNG header and a little zlib data: a few kB on disk, any size in its header."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    rows = zlib.compress(b"\x00" * (width + 1) * 4)
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def huge_headers() -> dict[str, bytes]:
    """Real files of each format, their headers rewritten to declare 20000 x 20000 pixels."""
    small = np.zeros((8, 8, 3), np.uint8)
    bmp = bytearray(cv2.imencode(".bmp", small)[1].tobytes())
    struct.pack_into("<ii", bmp, 18, 20000, -20000)
    gif = bytearray(b"GIF89a" + struct.pack("<HH", 20000, 20000) + b"\x00\x00\x00" + b"\x3b")
    webp = bytearray(cv2.imencode(".webp", small, [cv2.IMWRITE_WEBP_QUALITY, 101])[1].tobytes())  # VP8L
    bits = (16384 - 1) | ((16384 - 1) << 14)  # lossless WebP sizes end at 16384
    struct.pack_into("<I", webp, 21, bits | (struct.unpack_from("<I", webp, 21)[0] & ~0x0FFFFFFF))
    tiff = bytearray(cv2.imencode(".tiff", small)[1].tobytes())
    order = "<" if tiff[:2] == b"II" else ">"
    (ifd,) = struct.unpack_from(order + "I", tiff, 4)
    (count,) = struct.unpack_from(order + "H", tiff, ifd)
    for i in range(count):
        at = ifd + 2 + 12 * i
        tag, kind = struct.unpack_from(order + "HH", tiff, at)
        if tag in (256, 257):
            struct.pack_into(order + ("H" if kind == 3 else "I"), tiff, at + 8, 20000)
    return {
        "bomb.png": png_declaring(20000, 20000),
        "bomb.bmp": bytes(bmp),
        "bomb.gif": bytes(gif),
        "bomb.webp": bytes(webp),
        "bomb.tif": bytes(tiff),
    }


@pytest.mark.parametrize("name", sorted(huge_headers()))
def test_an_image_declaring_too_many_pixels_is_refused_from_its_header(name):
    data = huge_headers()[name]
    assert len(data) < 5000
    start = time.perf_counter()
    with pytest.raises(BadFrameError) as err:
        decode_image(data, name)
    assert time.perf_counter() - start < 0.05  # nothing was decoded
    size = "16384x16384 pixels (268 MP)" if name.endswith("webp") else "20000x20000 pixels (400 MP)"
    assert str(err.value) == f"{name}: {size} is above the 64 MP limit (resize it first)"


def test_a_file_in_no_format_whose_size_can_be_read_is_not_decoded():
    ppm = b"P6\n20000 20000\n255\n" + b"\x00" * 64  # OpenCV would read this one
    with pytest.raises(BadFrameError, match="x.png: not an image"):
        decode_image(ppm, "x.png")


def test_a_query_of_a_decompression_bomb_is_an_error_line_and_exit_1(tmp_path, tiny_map):
    (tmp_path / "bomb.png").write_bytes(png_declaring(20000, 20000))
    proc = run_cli("query", tiny_map, str(tmp_path / "bomb.png"), check=False)
    assert proc.returncode == 1 and "above the 64 MP limit" in proc.stdout
    assert one_error(proc.stderr.strip().splitlines()).startswith("error: ")


# -------------------------------------------------------------------------------------------- numbers


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (["--radius", "nan"], "positive_radius must be a finite number > 0 (got nan)"),
        (["--radius", "inf"], "positive_radius must be a finite number > 0 (got inf)"),
        (["--radius", "-1"], "positive_radius must be a finite number > 0 (got -1.0)"),
        (["--max-keypoints", "-5"], "max_keypoints must be an integer in 1..1000000 (got -5)"),
        (["--encoder", "nosuch"], "--encoder: unknown global model 'nosuch'"),
        (["--extractor", "effnet-lite0-vlad"], "--extractor: unknown local model 'effnet-lite0-vlad'"),
        (["--matcher", "lightglue"], "matcher lightglue takes the descriptors of aliked-n16"),
        (["--encoder", "netvlad-vgg16"], "netvlad-vgg16 ships without weights: give the file with"),
        (["--clusters", "7"], "num_clusters must be one of 8, 16, 32, 64, 128 (got 7)"),
    ],
)
def test_init_refuses_bad_settings_and_makes_no_file(tmp_path, args, reason):
    target = tmp_path / "m.vprdb"
    code, lines = cli("init", str(target), *args)
    assert code == 1 and one_error(lines).startswith(f"error: {reason}")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("command", "reason"),
    [
        (["query", "MAP", "SRC", "--top-x", "0"], "top_x must be an integer in 1..128 (got 0)"),
        (["query", "MAP", "SRC", "--threads", "0"], "threads must be an integer in 1..256 (got 0)"),
        (["query", "MAP", "SRC", "--threads", "-1"], "threads must be an integer in 1..256 (got -1)"),
        (["query", "MAP", "SRC", "--top-c", "0"], "top_c must be an integer in 1..10000 (got 0)"),
        (["query", "MAP", "SRC", "--sequence", "--reset-every", "-1"], "--reset-every must be >= 0"),
        (["query", "MAP", "SRC", "--sequence", "--max-speed", "100000000"], "sequence setting max_speed"),
        (["query", "MAP", "SRC", "--sequence", "--jump-probability", "nan"], "sequence setting jump_prob"),
        (["query", "MAP", "SRC", "--every", "0"], "every must be >= 1 (got 0)"),
        (["query", "MAP", "SRC", "--view", "--view-port", "70000"], "--view-port 70000: a port is 1..65535"),
        (["ingest", "MAP", "SRC", "--traverse", ""], "--traverse needs a name"),
        (["ingest", "MAP", "SRC", "--traverse", "  "], "--traverse needs a name"),
        (["ingest", "MAP", "SRC", "--traverse", "t", "--batch-size", "0"], "--batch-size must be >= 1"),
        (["eval", "MAP", "SRC", "--gt", "SRC", "--tolerance", "nan"], "--tolerance must be a finite"),
        (["eval", "MAP", "SRC", "--gt", "SRC", "--tolerance", "-1"], "--tolerance must be a finite"),
        (["compact", "MAP", "--top-x", "0"], "top X must be >= 1 for compaction"),
        (["serve", "MAP", "--port", "70000"], "--port 70000: a port is 1..65535, or 0 for any free one"),
        (["serve", "MAP", "--port", "-1"], "--port -1: a port is 1..65535, or 0 for any free one"),
    ],
)
def test_numbers_and_names_out_of_range_are_refused_before_anything_loads(tiny_map, route, command, reason):
    args = [{"MAP": tiny_map, "SRC": route}.get(a, a) for a in command]
    start = time.monotonic()
    code, lines = cli(*args)
    assert code == 1 and reason in one_error(lines), lines
    assert time.monotonic() - start < 10  # no model was loaded for it


def test_a_command_line_that_does_not_parse_is_one_line_and_exit_2(tiny_map):
    code, lines = cli("query", tiny_map, "x", "--top-x", "many")
    assert code == 2 and one_error(lines).startswith("error: Invalid value for '--top-x': ")
    code, lines = cli("ingest", tiny_map)
    assert code == 2 and "Missing argument 'source'" in one_error(lines) and "ingest --help" in lines[-1]


def test_an_unexpected_failure_is_one_line_not_a_traceback(tiny_map, monkeypatch):
    import vprdb.reports

    def broken(target):
        raise RuntimeError("something the code did not foresee\nsecond line")

    monkeypatch.setattr(vprdb.reports, "map_info", broken)
    code, lines = cli("info", tiny_map)
    assert code == 1
    assert one_error(lines) == (
        "error: internal error (RuntimeError: something the code did not foresee); please report it"
    )


# ---------------------------------------------------------------------------------------------- ports


def test_a_port_outside_the_range_exits_at_once_instead_of_hanging(tiny_map):
    for args in (
        ["serve", tiny_map, "--port", "70000"],
        ["query", tiny_map, "x.jpg", "--view-port", "-1", "--view"],
    ):
        proc = run_cli(*args, check=False, timeout=60)
        assert proc.returncode == 1 and "a port is 1..65535" in proc.stderr
        assert "Traceback" not in proc.stderr


def test_the_view_takes_the_next_free_port_of_a_busy_one_and_any_free_port_for_0():
    from vprdb.viewer import listen_port

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        got = listen_port("127.0.0.1", taken)
        assert got != taken and taken < got <= taken + 100
    assert listen_port("127.0.0.1", 0) > 0
    with pytest.raises(VprdbError, match="cannot listen on 203.0.113.7"):  # TEST-NET-3: not this machine
        listen_port("203.0.113.7", 8080)
    with pytest.raises(VprdbError, match="host 'no-such-host.invalid': cannot listen there"):
        listen_port("no-such-host.invalid", 8080)


def test_serve_on_a_busy_port_prints_the_port_it_bound(tiny_map):
    import select
    import signal
    import subprocess
    import sys

    from datapaths import REPO

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        proc = subprocess.Popen(
            [sys.executable, "-m", "vprdb", "serve", tiny_map, "--port", str(taken)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=REPO,
        )
        seen = b""
        deadline = time.monotonic() + 90
        try:
            while b"(Ctrl-C stops)" not in seen and time.monotonic() < deadline:
                ready, _, _ = select.select([proc.stderr], [], [], 1.0)
                if ready:
                    chunk = os.read(proc.stderr.fileno(), 65536)
                    if not chunk:
                        break
                    seen += chunk
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=60)
    text = seen.decode()
    assert f"port {taken} is in use" in text
    bound = int(text.split("on http://127.0.0.1:")[1].split(" ")[0])
    assert bound != taken and bound > 0


# ----------------------------------------------------------------------------------------------- URLs


def test_postgres_urls_mean_psycopg_and_other_backends_are_refused_without_a_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for text in ("postgres://u@h/db", "postgresql://u@h/db", "postgres+psycopg://u@h/db"):
        assert resolve(text)[1].drivername == "postgresql+psycopg"
    name, _ = resolve("postgresql://user:secret@h/db")
    assert "secret" not in name  # passwords stay out of every message
    for url in (f"sqlite:///{tmp_path}/m.db", "mysql://u@h/db", "duckdb:///:memory:"):
        code, lines = cli("init", url)
        assert code == 1 and one_error(lines).startswith("error: ")
    assert list(tmp_path.iterdir()) == []


def test_a_postgres_url_opens_a_map_on_postgresql(pg_database):
    url = "postgres://" + pg_database.split("://", 1)[1]
    code, lines = cli("init", url, "--max-keypoints", "64")
    assert code == 0, lines
    code, lines = cli("info", url, "--json")
    assert code == 0


# -------------------------------------------------------------------------------------- CSV and GT


def test_an_unterminated_quote_in_a_manifest_refuses_it_naming_the_line(tmp_path):
    write(tmp_path / "a.jpg")
    write(tmp_path / "b.jpg", seed=1)
    for text, line in (
        ('path,x,y\n"a.jpg,1,2\nb.jpg,3,4\n', 2),  # the quote would swallow the next row
        ('path,x,y\na.jpg,1,2\n"b.jpg,3,4', 3),  # the last row's quote is never closed
        ('path,x,y\n"a.jpg\nb.jpg",1,2\n', 2),  # a path over two lines
    ):
        (tmp_path / "m.csv").write_text(text)
        with pytest.raises(VprdbError, match=f"m.csv: line {line}: a quote"):
            list(open_source(str(tmp_path / "m.csv")))
        (tmp_path / "p.csv").write_text(text.replace("path", "name"))
        with pytest.raises(VprdbError, match=f"p.csv: line {line}: a quote"):
            open_source(str(tmp_path), positions=tmp_path / "p.csv")


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (
            "query_image,reference_index\na.jpg,abc\n",
            "line 2: reference_index 'abc' is not a whole number >= 0",
        ),
        ("query_image,reference_index\na.jpg,1.5\n", "line 2: reference_index '1.5' is not a whole number"),
        ("query_image,reference_index\na.jpg,-3\n", "line 2: reference_index '-3' is not a whole number"),
        ("query_image,reference_index\na.jpg,1\n,2\n", "line 3: query_image is empty"),
        (
            "query_image,reference_index\na.jpg,1\na.jpg,2\n",
            "line 3: a.jpg is listed twice, with two answers",
        ),
        ("query_image,x,y\na.jpg,nan,1\n", "line 2: x is nan"),
        ("query_image,x,y\na.jpg,1,\n", "line 2: y '' is not a number"),
        ("query_image,lat,lon\na.jpg,200,1\n", "line 2: lat/lon out of range"),
        ('query_image,reference_index\n"a.jpg,1\nb.jpg,2\n', "line 2: a quote is opened and never closed"),
    ],
)
def test_a_ground_truth_row_that_does_not_read_refuses_the_file_naming_the_line(tmp_path, text, reason):
    (tmp_path / "gt.csv").write_text(text)
    with pytest.raises(VprdbError) as err:
        load_ground_truth(tmp_path / "gt.csv")
    assert str(err.value) == f"{tmp_path / 'gt.csv'}: {reason}" or reason in str(err.value)
    assert "\n" not in str(err.value)


def test_eval_with_a_bad_ground_truth_is_one_line(tmp_path, tiny_map, route):
    (tmp_path / "gt.csv").write_text("query_image,reference_index\nframe_0000.jpg,abc\n")
    code, lines = cli("eval", tiny_map, route, "--gt", str(tmp_path / "gt.csv"))
    assert code == 1 and "reference_index 'abc' is not a whole number" in one_error(lines)


# ------------------------------------------------------------------------------------ files written


def test_render_and_eval_refuse_to_overwrite_a_file_without_force(tmp_path, tiny_map, route):
    out = tmp_path / "place.png"
    out.write_bytes(b"precious")
    code, lines = cli("render", tiny_map, "--place", "1", "--out", str(out))
    assert code == 1 and one_error(lines) == f"error: --out {out} already exists; add --force to overwrite it"
    assert out.read_bytes() == b"precious"
    code, _ = cli("render", tiny_map, "--place", "1", "--out", str(out), "--force")
    assert code == 0 and out.read_bytes().startswith(b"\x89PNG")
    code, lines = cli("render", tiny_map, "--place", "1", "--out", str(tmp_path))
    assert code == 1 and "is a folder" in one_error(lines)
    table = tmp_path / "table.csv"
    table.write_text("mine")
    (tmp_path / "gt.csv").write_text("query_image,reference_index\nframe_0000.jpg,0\n")
    code, lines = cli("eval", tiny_map, route, "--gt", str(tmp_path / "gt.csv"), "--csv", str(table))
    assert code == 1 and "--csv" in one_error(lines) and table.read_text() == "mine"


@pytest.mark.parametrize("where", ["under a file", "in a missing folder"])
def test_outputs_that_cannot_be_written_are_refused_before_the_work(tmp_path, tiny_map, route, where):
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file, not a folder")
    parent = blocker if where == "under a file" else tmp_path / "missing"
    reason = f"{blocker} is a file, not a folder" if where == "under a file" else f"the folder {parent}"
    gt = tmp_path / "gt.csv"
    gt.write_text("query_image,reference_index\nframe_0000.jpg,0\n")
    eval_cmd = ("eval", tiny_map, route, "--gt", str(gt), "--modes", "vanilla")
    for option in ("--csv", "--per-query-csv", "--pr-png", "--recall-png", "--sweep-csv"):
        code, lines = cli(*eval_cmd, option, str(parent / "out.x"))
        assert code == 1 and one_error(lines).startswith(f"error: {option} {parent / 'out.x'}: "), lines
        assert reason in lines[-1]
    code, lines = cli("render", tiny_map, "--place", "1", "--out", str(parent / "p.png"))
    assert code == 1 and reason in one_error(lines)
    if where == "under a file":  # a missing report or demo folder is made
        code, lines = cli(*eval_cmd, "--report", str(parent / "report"))
        assert code == 1 and one_error(lines).startswith(f"error: --report {parent / 'report'}: ")
        code, lines = cli("demo", "--out", str(blocker))
        assert code == 1 and one_error(lines) == f"error: --out {blocker}: is a file; give a folder"
    assert blocker.read_text() == "a file, not a folder" and sorted(p.name for p in tmp_path.iterdir()) == [
        "gt.csv",
        "notes.txt",
    ]


def test_png_outputs_are_png_whatever_their_name_says(tmp_path, tiny_map, route):
    gt = tmp_path / "gt.csv"
    gt.write_text("query_image,reference_index\nframe_0000.jpg,0\n")
    figure = tmp_path / "pr.figure"
    code, lines = cli("eval", tiny_map, route, "--gt", str(gt), "--modes", "vanilla", "--pr-png", str(figure))
    assert code == 0, lines
    assert figure.read_bytes().startswith(b"\x89PNG")


# --------------------------------------------------------------------------------- what the fuzzer found


def test_a_library_log_record_is_one_line_and_one_caused_by_ctrl_c_is_dropped(capsys):
    # SQLAlchemy's pool logs "Exception closing connection" with its traceback when Ctrl-C lands while
    # a connection closes; the command says `interrupted` itself
    import logging

    CliRunner().invoke(app, ["--help"])  # the command's set-up
    log = logging.getLogger("sqlalchemy.pool.impl.QueuePool")
    for exc in (KeyboardInterrupt(), OSError("disk gone")):
        try:
            raise exc
        except BaseException:
            log.error("Exception closing connection %r", "conn", exc_info=True)
    assert capsys.readouterr().err == "warning: Exception closing connection 'conn' (OSError: disk gone)\n"


def test_an_exception_in_a_finaliser_is_one_line_and_one_caused_by_ctrl_c_is_dropped(capsys):
    import gc

    class Closing:
        def __init__(self, exc: BaseException) -> None:
            self.exc = exc

        def __repr__(self) -> str:
            return "<closing>"

        def __del__(self) -> None:
            raise self.exc

    CliRunner().invoke(app, ["--help"])
    for exc in (KeyboardInterrupt(), OSError("disk gone")):
        Closing(exc)
        gc.collect()
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and "OSError: disk gone" in err


def test_ctrl_c_at_any_moment_of_an_ingest_exits_130_and_leaves_the_map_whole(tiny_map, route, tmp_path):
    import shutil
    import signal
    import subprocess
    import sys

    from datapaths import REPO
    from mapcheck import map_problems, recompute_gap

    codes = []
    for i, delay in enumerate((0.4, 1.0, 3.0, 6.0)):  # loading, opening the map, fitting, storing
        target = tmp_path / f"m{i}.vprdb"
        shutil.copy(tiny_map, target)
        proc = subprocess.Popen(
            [sys.executable, "-m", "vprdb", "ingest", str(target), route, "--traverse", "night"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            cwd=REPO,
        )
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        codes.append(proc.returncode)
        # -SIGINT: the signal came before the interpreter set up its handler (a busy machine starts it
        # slowly); a shell reports that as 130 too
        assert proc.returncode in (0, 130, -signal.SIGINT), (delay, err.decode())
        assert b"Traceback" not in err and b"internal error" not in err
        assert map_problems(str(target)) == [] and recompute_gap(str(target)) < 1e-9
    print("exit codes after Ctrl-C:", codes)


# `vprdb ingest` as the CLI runs it, with a Ctrl-C sent the moment the ingest's networks are done and
# the map is read again: where OpenVINO has left the thread an alternate signal stack it freed.
CTRL_C_AFTER_THE_NETWORKS = """
import os, signal, sys
from vprdb.store.mapstore import MapStore
count = MapStore.place_count
def interrupted_count(self):
    os.kill(os.getpid(), signal.SIGINT)
    return count(self)
MapStore.place_count = interrupted_count
from vprdb.cli import app
sys.argv = ["vprdb", *sys.argv[1:]]
app()
"""


def test_ctrl_c_after_the_networks_ran_is_an_interrupt_not_a_crash(tiny_map, route, tmp_path):
    import shutil
    import subprocess
    import sys

    from datapaths import REPO

    target = tmp_path / "m.vprdb"
    shutil.copy(tiny_map, target)
    argv = ["ingest", str(target), route, "--traverse", "night", "--frame-positions"]
    run = subprocess.run(
        [sys.executable, "-c", CTRL_C_AFTER_THE_NETWORKS, *argv],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert run.returncode == 130, run.stderr  # was -11 (SIGSEGV): the signal had no stack to run on
    assert run.stderr.strip().splitlines()[-1] == "interrupted"


def test_a_reader_of_stdout_that_goes_away_ends_the_query_quietly(tiny_map, route):
    import subprocess
    import sys

    from datapaths import REPO

    proc = subprocess.Popen(
        [sys.executable, "-m", "vprdb", "query", tiny_map, route],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )
    assert proc.stdout.readline().startswith(b"{")
    proc.stdout.close()  # `vprdb query ... | head -1`
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, 1)
    assert b"Traceback" not in err and b"Broken pipe" not in err and b"Exception ignored" not in err


def test_a_decoder_that_fails_writes_nothing_of_its_own_on_stderr(capfd):
    good = cv2.imencode(".png", np.zeros((40, 40, 3), np.uint8))[1].tobytes()
    zero_height = good[:20] + struct.pack(">I", 0) + good[24:]
    for data in (good[: len(good) - 30] + good[-12:], zero_height):
        with pytest.raises(BadFrameError, match="x.png: "):
            decode_image(data, "x.png")
    assert capfd.readouterr().err == ""  # libpng's and OpenCV's own lines would land here


def test_the_cluster_consistency_set_of_a_map_without_ps_values_warns_nothing():
    import warnings

    from vprdb.evaluate.collect import default_consistent_clusters
    from vprdb.utility import UtilityState, UtilityView

    n, k = 3, 8  # no cluster present, no place with a negative: every PS value nan
    state = UtilityState(np.zeros((n, k)), np.zeros(n, np.int64), np.zeros(k))
    view = UtilityView.build(
        np.arange(1, n + 1),
        np.ones(n, np.int64),
        np.arange(n),
        np.zeros((n, 2)),
        np.zeros((n, k), bool),
        state,
    )
    assert np.isnan(view.ps).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "Mean of empty slice" reached stderr
        assert len(default_consistent_clusters(view, 3)) == 3
