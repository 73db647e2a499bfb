"""What the README and the guide's pages (``docs/``) state of the frames, the node and its files, checked against the
DBC and the code (issue 20, section 6): the frame table's signals and bit positions, the candump line's IDs and
cycles, the PIL sample's step count, every telemetry file a command replays exists (or an earlier command of its
block writes it); and the pages hold together (issue 22, section 5): the README's contents line, every relative
link reaching a file and every anchor a heading, the README a guide of at most 300 lines linking every page."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from vimu import dbc
from vimu.firmware_sim import scenarios
from vimu.firmware_sim.frames import OUTPUT_NAMES, Frames

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
#: every page of the documentation: the README and the guide's pages
PAGES = {p: p.read_text() for p in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]}
FRAMES_PAGE = (REPO / "docs" / "protocol-and-frames.md").read_text()
IN_THE_LOOP = (REPO / "docs" / "in-the-loop.md").read_text()
DB = dbc.load()


def _frame_rows() -> dict[str, list[str]]:
    """The rows of the frame table (``| ID | Message | Cycle | Bytes 0-1 | Bytes 2-3 | Bytes 4-5 | Bytes 6-7 |``),
    by message name: the cells."""
    table = FRAMES_PAGE.split("| ID (default) | Message | Cycle |", 1)[1].split("\n\n", 1)[0]
    rows = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        name = cells[1].strip("`")
        rows[name] = cells
    return rows


ROWS = _frame_rows()


def _parts(cell: str) -> list[tuple[str, str | None]]:
    """(signal name, its parenthesised note or None) of a cell, split at the commas and semicolons outside
    parentheses: ``AngleFilter (bits 48-50), AngleValid (51)`` -> [("AngleFilter", "bits 48-50"), ...]."""
    out, depth, part = [], 0, ""
    for ch in cell + ",":
        depth += ch == "("
        depth -= ch == ")"
        if ch in ",;" and depth == 0:
            m = re.match(r"\s*(\w+)(?:\s*\((.*)\))?", part)
            if m and m.group(1)[0].isupper():
                out.append((m.group(1), m.group(2)))
            part = ""
        else:
            part += ch
    return out


def _span(note: str) -> tuple[int, int] | None:
    """The bits a note gives: ``byte 7`` -> (56, 63), ``bits 48-50`` -> (48, 50), ``bit 60`` or ``51`` -> (51, 51)."""
    if m := re.fullmatch(r"byte (\d+)", note):
        return 8 * int(m[1]), 8 * int(m[1]) + 7
    if m := re.fullmatch(r"bits (\d+)-(\d+)", note):
        return int(m[1]), int(m[2])
    if m := re.fullmatch(r"(?:bit )?(\d+)", note):
        return int(m[1]), int(m[1])
    return None


@pytest.mark.parametrize("name", OUTPUT_NAMES)
def test_the_frame_table_names_every_signal_where_the_dbc_puts_it(name: str) -> None:
    """Each output frame's row: every signal of the DBC and no other, each in the column of its bytes, each note
    of a position (``(byte 7)``, ``(bits 48-50)``, ``(51)``) that of the signals it closes. Issue 20: IMU_Status said
    "FrameCounter (byte 7)" where the DBC has 6 bits and Mode; IMU_Angles lacked AngleInputLate."""
    msg = DB.get_message_by_name(name)
    signals = {s.name: (s.start, s.start + s.length - 1) for s in msg.signals}
    cells = ROWS[name]
    assert cells[2] == f"{msg.cycle_time} ms", cells[2]
    named: list[str] = []
    for column, cell in enumerate(cells[3:7]):
        pending: list[str] = []
        for signal, note in _parts(cell):
            assert signal in signals, f"{name}: {signal} is no signal of the DBC's {name}"
            lo, hi = signals[signal]
            assert 16 * column <= lo and hi <= 16 * column + 15, f"{name}: {signal} is not in bytes {2 * column}-" \
                                                                 f"{2 * column + 1}"
            named.append(signal)
            pending.append(signal)
            span = None if note is None else _span(note)
            if span is not None:
                inside = [s for s in pending if not (span[0] <= signals[s][0] and signals[s][1] <= span[1])]
                assert not inside, f"{name}: {inside} not within bits {span[0]}-{span[1]} ({note})"
                if len(pending) == 1 and note and not note.startswith("byte"):
                    assert signals[signal] == span, f"{name}: {signal} is bits {signals[signal]}, not {note}"
            if note is not None:
                pending = []
    assert sorted(named) == sorted(signals), f"{name}: the row lacks {sorted(set(signals) - set(named))}"


def test_the_candump_line_lists_every_output_id_at_its_cycle() -> None:
    """Issue 20: the line lacked 0x108 and 0x109."""
    line = next(ln for ln in README.splitlines() if ln.startswith("candump vcan0"))
    said: dict[int, set[int]] = {}
    for ids, ms in re.findall(r"([\dA-F, -]+?) every (\d+) ms", line.split("#", 1)[1]):
        for part in ids.replace(" ", "").strip(",").split(","):
            lo, _, hi = part.partition("-")
            said.setdefault(int(ms), set()).update(range(int(lo, 16), int(hi or lo, 16) + 1))
    frames = Frames()
    actual: dict[int, set[int]] = {}
    for name in OUTPUT_NAMES:
        actual.setdefault(DB.get_message_by_name(name).cycle_time, set()).add(frames.frame_id(name))
    assert said == actual


def test_the_pil_sample_sends_the_steps_of_its_command() -> None:
    """Issue 20: the sample said 2000 steps where the sine sends 6000 (its nominal 60 s at 100 Hz)."""
    command = re.search(r"^vimu pil --scenario (\w+) --filter ([\w-]+) --out (\w+)", IN_THE_LOOP, re.MULTILINE)
    assert command is not None and "--duration" not in command.group(0)
    sample = re.search(rf"PIL lockstep, {command[2]} on scenario {command[1]}: (\d+) steps sent, (\d+) answered",
                       IN_THE_LOOP)
    assert sample is not None
    steps = round((scenarios.make(command[1]).duration or 60.0) * 100)  # vimu pil: the nominal length, else 60 s
    assert int(sample[1]) == int(sample[2]) == steps


def _blocks() -> list[list[str]]:
    return [block.splitlines() for text in PAGES.values()
            for block in re.findall(r"```sh\n(.*?)```", text, re.DOTALL)]


def test_every_telemetry_file_a_command_replays_exists() -> None:
    """Issue 20: ``--telemetry ride_log.csv`` pointed nowhere. A file a command of any page reads is in the repository,
    beside it (../shared, the project's data), or written by an earlier command of the same block."""
    checked = 0
    for block in _blocks():
        written: set[str] = set()
        for line in block:
            for path in re.findall(r"--telemetry (\S+)", line):
                if path in written:
                    continue
                if path.startswith("../shared/") and not (REPO.parent / "shared").is_dir():
                    pytest.skip("../shared is not beside this checkout (a worktree)")
                assert (REPO / path).is_file(), f"{path}: no such file ({line.strip()})"
                checked += 1
            written.update(re.findall(r"(?:-o|--out) (\S+)", line))
    assert checked >= 2


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but ``-`` and ``_`` dropped, spaces to ``-``."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_contents_name_every_section_in_order_and_each_link_reaches_it() -> None:
    contents = README.split("**Contents:** ", 1)[1].split("\n", 1)[0]
    links = re.findall(r"\[([^\]]+)\]\(#([^)]+)\)", contents)
    headings = re.findall(r"^## (.+)$", README, re.M)
    assert [name for name, _ in links] == headings
    assert [target for _, target in links] == [_anchor(h) for h in headings]


def _unfenced(text: str) -> str:
    """A page without its fenced blocks (a ``#`` comment in one is no heading, a ``[-i IF]`` no link)."""
    return re.sub(r"^```.*?^```", "", text, flags=re.MULTILINE | re.DOTALL)


def _prose(text: str) -> str:
    """A page without its fenced blocks and inline code."""
    return re.sub(r"`[^`\n]*`", "", _unfenced(text))


def _anchors(text: str) -> set[str]:
    """The anchors of a page's headings, as GitHub makes them (a repeated one gets ``-1``, ``-2``, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for heading in re.findall(r"^#{1,6} (.+)$", _unfenced(text), re.MULTILINE):
        anchor = _anchor(heading)
        out.add(f"{anchor}-{seen[anchor]}" if anchor in seen else anchor)
        seen[anchor] = seen.get(anchor, 0) + 1
    return out


LINKED = [*PAGES, *(REPO / "bench" / "report").glob("*.md")]


@pytest.mark.parametrize("page", LINKED, ids=[p.relative_to(REPO).as_posix() for p in LINKED])
def test_every_relative_link_reaches_a_file_and_every_anchor_a_heading(page: Path) -> None:
    """Issue 22: the README's text moved to ``docs/`` and its figures to ``bench/report/``; a link left pointing
    where a section was is a dead end for the reader."""
    text = page.read_text()
    dead = []
    for target in re.findall(r"\[[^\]]*\]\(([^)\s]+)\)", _prose(text)):
        if re.match(r"[a-z]+:", target):
            continue  # http(s), mailto: not this repository's
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists() or REPO not in file.parents:
            dead.append(f"{target}: no such file")
        elif anchor and (file.suffix != ".md" or anchor not in _anchors(file.read_text())):
            dead.append(f"{target}: no heading #{anchor} in {file.relative_to(REPO)}")
    assert not dead, f"{page.relative_to(REPO)}: " + "; ".join(dead)


def test_the_readme_is_a_guide_that_links_every_page() -> None:
    """Issue 22: the README was 1,190 lines with the layout near its end. It stays at most 300 lines, links every page
    of ``docs/``, and its layout section names where 0x0E5 is handled, where a filter, a reading source and a
    subcommand go."""
    assert len(README.splitlines()) <= 300, f"README.md: {len(README.splitlines())} lines"
    linked = {target.split("#")[0] for target in re.findall(r"\]\((docs/[^)\s]+)\)", README)}
    pages = {p.relative_to(REPO).as_posix() for p in PAGES if p.parent.name == "docs"}
    assert pages and pages <= linked, f"README.md does not link {sorted(pages - linked)}"
    layout = README.split("\n## Where to work", 1)[1].split("\n## ", 1)[0]
    for where in ("protocol.py", "filters/", "registry.py", "sensors/source.py", "cli.py", "SUBCOMMANDS"):
        assert where in layout, f"the layout section does not say where {where} is"


def test_every_path_the_layout_names_exists() -> None:
    """The layout section's tree and its "where things go" list name real files and folders: a module moved or
    renamed without the README fails here. In the tree a name is under the top-level folder its block starts with
    (``node.py`` under ``firmware_sim/``); in the list paths are written from the checkout's root."""
    layout = README.split("\n## Where to work", 1)[1].split("\n## ", 1)[0]
    tree, rest = layout.split("```\n", 2)[1], layout.split("```\n", 2)[2]
    missing, top = [], REPO
    for line in tree.splitlines():
        first = line.split()[0] if line.strip() else ""
        if not line.startswith(" ") and first.endswith("/"):
            top = REPO / first.rstrip("/")
        elif not line.startswith(" ") and "/" in first:  # dbc/vimu.dbc
            top = REPO / first.split("/")[0]
        words = re.findall(r"(?<![\w.`-])([\w]+(?:/[\w]+)*(?:\.py|\.dbc|/))(?=[\s,:;)]|$)", line.split("  ", 1)[0]
                           + " " + line.split("  ", 1)[-1])
        for w in words:
            if not any((base / w).exists() for base in (REPO, top, top / "sensors", top / "filters")):
                missing.append(w)
    for path in re.findall(r"`((?:dbc|firmware_sim|analysis|hil|tools|tests|bench|docs)/[\w/.]+)`", rest):
        if "<" not in path and not (REPO / path).exists():
            missing.append(path)
    assert not missing, f"the README's layout names paths that do not exist: {sorted(set(missing))}"
    assert len(re.findall(r"\.py\b", tree)) >= 30  # the tree was read
