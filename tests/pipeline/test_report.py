"""The run report (``pipeline.report``, ``d2hc report``) on small run folders made here: a real
run store with a few views plus the files the later stages write (products, previews, coverage,
tasks.jsonl, eval.json), and a partial folder without them."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline import cli
from pipeline.report import NoRunError, write_report
from pipeline.report import inputs
from pipeline.report.inputs import TaskRecord, coverage_stats, latest_run, read_task_records
from pipeline.run_folder import REPORT_FILES_DIR
from pipeline.store import RunStore
from pipeline.stages.registry import REGISTRY

V, H, W = 5, 40, 50                      # 2000 pixels per view
KEPT = (0.1, 0.2, 0.4, 0.8)              # filter's kept share of views 0..3; view 4 fails
RUN_START = 1_800_000_000.0
CONFIG = {"merge": {"file_name": "merged.ply", "formats": ["ply", "laz"]},
          "dsm": {"enabled": True}, "ortho": {"enabled": True}}


def _store(out: Path) -> RunStore:
    return RunStore.create_or_open(out, REGISTRY, V, H, W,
                                   {n: f"fp-{n}" for n in REGISTRY.fingerprint_names}, CONFIG)


def _infer(store: RunStore, views) -> None:
    rows = np.linspace(10.0, 20.0, H, dtype=np.float32)[:, None]
    for v in views:
        depth = np.repeat(rows + v, W, axis=1)
        depth[:3] = 0.0                       # no depth: drawn white
        prob = np.tile(np.linspace(0, 1, W, dtype=np.float32), (H, 1))
        store.write_view("infer", v, depth=depth, prob=prob,
                         info={"label": f"IMG_{v:04d}", "seconds": 0.5})


def _filter(store: RunStore, v: int, share: float) -> None:
    mask = np.zeros(H * W, dtype=bool)
    mask[:round(share * H * W)] = True
    mask = mask.reshape(H, W)
    store.write_view("filter", v, info={"label": f"IMG_{v:04d}", "missing_neighbors": []},
                     filtered_depth=np.where(mask, 12.0, 0.0).astype(np.float32), mask=mask,
                     c_geo=np.ones((H, W), np.float32), num_consistent=mask.astype(np.uint8),
                     ground_bounds=np.array([0.0, 0.0, 1.0, 1.0]),
                     num_points=np.int64(mask.sum()))


def _png(path: Path, mode: str, size: tuple[int, int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    channels = {"RGBA": 4, "L": 1}[mode]
    pixels = np.random.default_rng(0).integers(0, 255, (size[1], size[0], channels), np.uint8)
    Image.fromarray(pixels.squeeze(), mode).save(path)


def _task(stage, key, worker, start, seconds, run=RUN_START, computed=(1,)) -> dict:
    return {"stage": stage, "key": key, "computed": list(computed), "skipped": [], "failed": [],
            "seconds": seconds, "started": RUN_START + start, "worker": worker,
            "peak_rss_mb": 100.0 + seconds, "num_points": 0, "run_started_unix": run}


TASKS = [_task("infer", "infer-0", "hostA:11", 0, 10),
         _task("infer", "infer-2", "hostA:11", 5, 10),
         _task("filter", "filter-0", "hostA:11", 20, 10),
         _task("infer", "infer-4", "hostB:22", 0, 25),
         _task("fuse", "t_000_000", "hostB:22", 25, 15),
         _task("infer", "infer-0", "hostA:11", 0, 99, run=RUN_START - 3600)]  # an earlier run


def make_run(out: Path, complete: bool = True) -> Path:
    """A run folder: a complete one with every input of the report, or a partial one (2 views
    inferred, nothing else, run.json of a driver that is gone)."""
    store = _store(out)
    state = {"state": "running", "pid": 999_999_999, "host": "nohost", "scene": "/data/block7",
             "started_unix": RUN_START, "started_utc": "2027-01-15T08:00:00Z"}
    (out / "config.yaml").write_text("# resolved config\nmerge:\n  file_name: merged.ply\n")
    if not complete:
        _infer(store, (0, 3))
        (out / "run.json").write_text(json.dumps(state))
        return out
    _infer(store, range(V))
    for v, share in enumerate(KEPT):
        _filter(store, v, share)
    store.mark_failed("filter", 4, RuntimeError("neighbours unreadable"), label="IMG_0004")
    store.mark_done("tile", "run", {"num_tiles": 1})
    store.mark_done("fuse", "t_000_000", {"num_points": 12345})
    store.mark_done("merge", "run", {"num_points": 12345, "path": str(out / "merged.ply")})
    state.update({"state": "incomplete", "scheduler": "scheduler: tcp://127.0.0.1:1, 2 workers",
                  "finished_unix": RUN_START + 41.0,
                  "stage_wall_s": {s: 1.5 for s in REGISTRY.names}})
    (out / "run.json").write_text(json.dumps(state))
    for name, size in (("merged.ply", 1000), ("merged.laz", 300), ("dsm.tif", 4096),
                       ("ortho.tif", 2048)):
        (out / name).write_bytes(b"\0" * size)
    _png(out / "ortho.png", "RGBA", (300, 200))
    _png(out / "dsm_hillshade.png", "L", (300, 200))
    (out / "rasters").mkdir()
    coverage = np.zeros((60, 80), np.uint16)
    coverage[10:50, 10:70] = 3
    coverage[20:30, 20:30] = 7
    np.save(out / "rasters" / "coverage.npy", coverage)
    (out / "eval.json").write_text(json.dumps({
        "cloud": {"per_tau": [{"tau": 0.1, "precision": 0.91, "recall": 0.8, "f_score": 0.8515,
                               "num_pred_downsampled": 10}],
                  "accuracy_mean": 0.05, "completeness_mean": 0.07, "num_pred": 12345},
        "dsm": {"rmse_m": 0.42, "median_abs_m": 0.11, "within_tolerance": 0.93,
                "tolerance_m": 0.5, "completeness": 0.97},
        "ortho": {"mae": 3.5, "ssim": 0.88}}))
    lines = [json.dumps(t) for t in TASKS] + ['{"stage": "merge", "se']   # a torn last line
    (out / "tasks.jsonl").write_text("\n".join(lines))
    return out


class _Page(HTMLParser):
    """Images, links and scripts of a page."""

    def __init__(self):
        super().__init__()
        self.images, self.links, self.scripts = [], [], 0

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs["src"])
        if "href" in attrs:
            self.links.append(attrs["href"])
        self.scripts += tag == "script"


def _parse(text: str) -> _Page:
    page = _Page()
    page.feed(text)
    return page


def _section(text: str, anchor: str) -> str:
    match = re.search(rf'<section id="{anchor}">(.*?)</section>', text, re.S)
    assert match, f"no section {anchor}"
    return match.group(1)


def test_complete_run_report(tmp_path):
    out = make_run(tmp_path / "out")
    path = write_report(out, REGISTRY)
    assert path == out / "report.html"
    text = path.read_text()
    page = _parse(text)
    assert page.scripts == 0
    # every image is a readable PNG under the run folder, referenced relatively
    # ortho, dsm, coverage, filter, 4 views, workers
    assert len(page.images) == 1 + 1 + 1 + 1 + 4 + 1
    for src in page.images + page.links:
        assert not re.match(r"^[a-z]+:", src) and not src.startswith("/"), src
    for src in page.images:
        file = out / src
        assert file.resolve().is_relative_to(out.resolve()) and file.is_file(), src
        with Image.open(file) as image:
            assert image.format == "PNG"
            image.verify()
    assert sorted(p.name for p in (out / REPORT_FILES_DIR).iterdir()) == sorted(
        Path(s).name for s in page.images)
    assert "could not be built" not in text
    for anchor in ("ortho", "dsm", "coverage", "filter", "views", "workers", "quality"):
        assert 'class="missing"' not in _section(text, anchor), anchor

    stages = _section(text, "stages")
    for stage in REGISTRY.names:
        assert f"<td>{stage}</td>" in stages
    infer_row = re.search(r"<tr><td>infer</td>(.*?)</tr>", stages).group(1)
    cells = re.findall(r">([^<]*)</td>", infer_row)
    # done, total, failed, wall s, tasks, task s, computed, skipped, task failures, peak RSS
    assert cells == ["5", "5", "0", "1.5", "3", "45", "3", "0", "0", "125"]
    assert "1 earlier run" in stages and "1 unreadable line" in stages

    products = _section(text, "products")
    for name, size in (("merged.ply", "1000 B"), ("merged.laz", "300 B"), ("dsm.tif", "4.0 KiB"),
                       ("ortho.tif", "2.0 KiB"), ("eval.json", None)):
        assert f">{name}</a>" in products
        if size:
            assert size in products
    assert products.count("12,345") == 2           # points of the PLY and the LAZ
    assert 'class="missing"' not in products

    assert ("min 10.0% (IMG_0000), median 30.0%, max 80.0% (IMG_0003)"
            in _section(text, "filter"))
    assert ("50.0% of 4,800 cells (80 x 60) are seen by at least one view; covered cells are "
            "seen by 3 views (median), at most 7") in _section(text, "coverage")
    quality = _section(text, "quality")
    for value in ("0.8515", "0.42", "0.88", "0.97"):
        assert f">{value}</td>" in quality
    failures = _section(text, "failures")
    assert "neighbours unreadable" in failures and "IMG_0004" in failures
    assert "incomplete" in text and "/data/block7" in text


def test_partial_run_says_what_is_missing(tmp_path):
    out = make_run(tmp_path / "out", complete=False)
    text = write_report(out, REGISTRY).read_text()
    missing = " ".join(re.findall(r'<p class="missing">(.*?)</p>', text, re.S))
    for said in ("ortho.png does not exist", "dsm_hillshade.png does not exist",
                 "rasters/coverage.npy does not exist", "tasks.jsonl does not exist",
                 "eval.json does not exist", "no view has been filtered yet",
                 "Not produced (yet): merged.ply, merged.laz, dsm.tif"):
        assert said in missing, said
    assert "could not be built" not in text
    assert "<td>stopped</td>" in text            # run.json says running, its driver is gone
    page = _parse(text)
    assert [Path(s).name for s in page.images] == ["view_000000.png", "view_000003.png"]
    assert all((out / s).is_file() for s in page.images)


def test_rewrite_drops_images_of_inputs_now_gone(tmp_path):
    out = make_run(tmp_path / "out")
    write_report(out, REGISTRY)
    assert (out / REPORT_FILES_DIR / "ortho.png").is_file()
    (out / "ortho.png").unlink()
    text = write_report(out, REGISTRY).read_text()
    assert not (out / REPORT_FILES_DIR / "ortho.png").exists()
    assert "ortho.png does not exist" in _section(text, "ortho")


def test_damaged_input_costs_only_its_section(tmp_path):
    out = make_run(tmp_path / "out")
    (out / "eval.json").write_text("{not json")
    text = write_report(out, REGISTRY).read_text()
    assert "could not be built: ValueError" in _section(text, "quality")
    assert "eval.json: not valid JSON" in _section(text, "quality")
    assert 'class="missing"' not in _section(text, "workers")


def test_no_run_is_an_error(tmp_path):
    with pytest.raises(NoRunError, match="holds no d2hc run"):
        write_report(tmp_path, REGISTRY)
    with pytest.raises(NoRunError, match="no such run folder"):
        write_report(tmp_path / "absent", REGISTRY)


# --- the numbers behind the sections -------------------------------------------------------------
def _records(tasks) -> list[TaskRecord]:
    return [inputs._record(t) for t in tasks]


def test_task_records_latest_run_and_totals(tmp_path):
    (tmp_path / "tasks.jsonl").write_text("\n".join(json.dumps(t) for t in TASKS) + "\n[1]\n\n")
    records, bad = read_task_records(tmp_path / "tasks.jsonl")
    assert len(records) == len(TASKS) and bad == 1
    latest, earlier = latest_run(records)
    assert earlier == 1 and len(latest) == len(TASKS) - 1
    assert latest_run(records, since=RUN_START - 1) == (latest, 1)   # run.json's start
    assert latest_run(records, since=RUN_START + 60) == ([], 2)      # a resume, no task yet
    totals = inputs.stage_task_totals(latest)
    assert list(totals) == ["infer", "filter", "fuse"]
    infer = totals["infer"]
    assert (infer.tasks, infer.seconds, infer.peak_rss_mb) == (3, 45, 125)
    assert read_task_records(tmp_path / "none.jsonl") is None


def test_worker_busy_share_counts_overlapping_tasks_once():
    latest, _ = latest_run(_records(TASKS))
    use = {u.worker: u for u in inputs.worker_use(latest)}
    # span 0..40 s; hostA runs 0-10 and 5-15 (overlapping: 15 s) and 20-30: busy 25 s
    a, b = use["hostA:11"], use["hostB:22"]
    assert (a.tasks, a.busy_s, a.share) == (3, pytest.approx(25), pytest.approx(0.625))
    assert (b.tasks, b.busy_s, b.share) == (2, pytest.approx(40), pytest.approx(1.0))


@pytest.mark.parametrize("block_cells", [1 << 22, 7])
def test_coverage_stats_exact(monkeypatch, block_cells):
    monkeypatch.setattr(inputs, "_COVERAGE_BLOCK_CELLS", block_cells)
    coverage = np.array([[0, 0, 1, 2], [3, 3, 0, 5]], np.uint16)
    stats = coverage_stats(coverage)
    assert (stats.cells, stats.covered_share, stats.max_views, stats.median_views) == \
        (8, 0.625, 5, 3)
    coverage = np.random.default_rng(1).integers(0, 9, (37, 23)).astype(np.uint16)
    stats = coverage_stats(coverage)
    covered = coverage[coverage > 0]
    assert stats.median_views == np.median(covered) and stats.max_views == covered.max()
    assert stats.covered_share == pytest.approx(covered.size / coverage.size)
    assert coverage_stats(np.zeros((3, 3), np.uint16)).median_views is None


def test_evenly_spaced_keeps_ends():
    assert inputs.evenly_spaced(list(range(5)), 4) == [0, 1, 3, 4]
    assert inputs.evenly_spaced([7, 8], 4) == [7, 8]
    assert inputs.evenly_spaced(list(range(1000)), 3) == [0, 500, 999]


# --- the command ---------------------------------------------------------------------------------
@pytest.fixture
def report_command(monkeypatch):
    """``pipeline.cli`` with the report command (registered in COMMANDS by the pipeline's
    wiring; added here when not yet)."""
    if "report" not in cli.COMMANDS:
        monkeypatch.setattr(cli, "COMMANDS", cli.COMMANDS + ("report",))
    return cli


def test_cli_writes_the_page(tmp_path, report_command, capsys):
    out = make_run(tmp_path / "out")
    assert report_command.main(["report", str(out)]) == 0
    first = (out / "report.html").read_text()
    (out / "report.html").unlink()
    (out / "eval.json").unlink()
    assert report_command.main(["report", str(out)]) == 0
    second = (out / "report.html").read_text()
    assert "eval.json does not exist" in second and "eval.json does not exist" not in first
    assert report_command.main(["report", str(tmp_path / "empty")]) == 2
    (tmp_path / "empty").mkdir()
    assert report_command.main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "d2hc report: error:" in err and "holds no d2hc run" in err


# --- in a browser --------------------------------------------------------------------------------
_CHECK = """<script>window.addEventListener("load", () => {
  const all = Array.from(document.images);
  const ok = all.filter(i => i.complete && i.naturalWidth > 0).length;
  document.title = `loaded:${ok}/${all.length}`;
});</script></body>"""


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed")
def test_page_loads_in_headless_chromium(tmp_path):
    """Chromium opens the page and decodes every image. The check runs on a copy of the page
    with a small script added (the report itself has none), beside it so paths resolve alike."""
    out = make_run(tmp_path / "out")
    text = write_report(out, REGISTRY).read_text()
    count = len(_parse(text).images)
    check = out / "_check.html"
    check.write_text(text.replace("</body>", _CHECK))
    result = subprocess.run(
        ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
         f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom",
         check.as_uri()], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr[-2000:]
    title = re.search(r"<title>(.*?)</title>", result.stdout)
    assert title and title.group(1) == f"loaded:{count}/{count}", result.stdout[:500]
