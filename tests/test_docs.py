"""The generated documentation: fresh against its records, links that resolve, a README example that runs."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import pathlib
import re
import shutil

import numpy as np
import pytest

from benchmarks import report, report_docs, report_records

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def test_generated_files_are_fresh():
    stale = report.stale(ROOT)
    assert not stale, f"stale generated files {[str(p.relative_to(ROOT)) for p in stale]}: run " \
                      "`python -m benchmarks.report`"


def test_check_fails_on_a_stale_page(tmp_path, monkeypatch):
    for name in ("results", "checkpoints"):
        (tmp_path / name).symlink_to(ROOT / name)
    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    shutil.copy(README, tmp_path / "README.md")
    monkeypatch.setattr(report, "ROOT", tmp_path)
    assert report.main(["--check"]) == 0
    page = tmp_path / "docs" / "findings.md"
    page.write_text(page.read_text().replace("| push | joint |", "| push | joint (edited) |", 1))
    assert report.main(["--check"]) == 1
    assert report.stale(tmp_path) == [page]
    # A hand edit of the README's headline block is stale too; prose outside it is not generated.
    page.write_text(report.generate(tmp_path)[page])
    readme = tmp_path / "README.md"
    text = readme.read_text()
    readme.write_text(text.replace("# fbfm-jax", "# fbfm-jax, edited"))
    assert report.stale(tmp_path) == []
    # Any change inside the block: here a character in its first table row, whatever the numbers are.
    edited = re.sub(r"(<!-- headline:start -->.*?\n\| [a-z_]+ \| [a-z]+ \| )", r"\g<1>9", text, count=1, flags=re.S)
    assert edited != text
    readme.write_text(edited)
    assert report.stale(tmp_path) == [readme]


def test_readme_headline_block_needs_its_markers():
    with pytest.raises(ValueError, match="headline:start"):
        report_docs.with_headline("# no markers here\n", ROOT / "results")


def test_headline_follows_the_named_campaign(tmp_path, monkeypatch):
    """Pointing HEADLINE_CAMPAIGN elsewhere builds the table from that campaign's records alone."""
    (tmp_path / "new_grid").mkdir()
    for suffix in (".json", ".csv"):
        shutil.copy(ROOT / "results" / "grid_cpu" / f"push_ball_stop{suffix}", tmp_path / "new_grid")
    monkeypatch.setattr(report_docs, "HEADLINE_CAMPAIGN", "new_grid")
    table = "\n".join(report_docs.headline_table(tmp_path))
    with (tmp_path / "new_grid" / "push_ball_stop.csv").open() as f:
        rows = {(r["task"], r["arch"], r["method"]): r for r in csv.DictReader(f)}
    sync, fbfm = rows["push", "joint", "sync"], rows["push", "joint", "fbfm"]
    assert f"| push | joint | {100 * float(sync['success']):.1f} [{100 * float(sync['ci_low']):.1f}, " in table
    assert f"+{fbfm['vs_rtc_wins']}/-{fbfm['vs_rtc_losses']} (p = {float(fbfm['vs_rtc_p']):.2g}) |" in table
    assert "results/new_grid/push_ball_stop.json" in table and "results/grid/" not in table
    assert f"{sync['episodes']} paired episodes" in table
    cfg = json.loads((tmp_path / "new_grid" / "push_ball_stop.json").read_text())["config"]
    assert f", delay {cfg['delay']}, execution horizon {cfg['execution'] or cfg['delay']}," in table
    assert table.count("\n| push") == 1 and table.count("\n| ball_stop") == 1


def test_headline_refuses_a_campaign_with_two_settings_of_a_cell(monkeypatch):
    # grid_cpu holds push/joint FBFM at kp 1 and at kp 31.6: the table could only pick one silently.
    monkeypatch.setattr(report_docs, "HEADLINE_CAMPAIGN", "grid_cpu")
    with pytest.raises(ValueError, match="push_ball_stop.*push_kp31.6.*push/joint"):
        report_docs.headline_table(ROOT / "results")


def test_store_outcomes_agree_with_the_record():
    """The paired tables read stores episode by episode; their sums are the record's success counts."""
    camp = report_records.Campaign(ROOT / "results", "grid_cpu")
    for row in camp.runs["push_ball_stop"]["rows"]:
        x = report_records.store_outcomes(camp.dir / "push_ball_stop", f"{row['task']}/{row['arch']}", row["method"])
        assert x.dtype == np.bool_ and x.size == row["episodes"]
        assert int(x.sum()) == row["successes"], row
    with pytest.raises(ValueError, match="no episodes of 'bid'"):
        report_records.store_outcomes(camp.dir / "push_ball_stop", "push/joint", "bid")


def test_readme_is_at_most_250_lines():
    n = len(README.read_text().splitlines())
    assert n <= 250, f"README.md has {n} lines; the limit is 250"


def _readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_readme_example_runs():
    blocks = _readme_python_blocks()
    assert blocks, "README.md has no python example"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks[0], "README.md", "exec"), {})
    first, shape = out.getvalue().splitlines()[:2]
    lam, correction = (float(v) for v in first.split())
    # The guidance weight is clamped at beta (App. B); at tau = 0.3 it is below the clamp and positive.
    assert 0 < lam <= 10.0 and correction > 0
    assert shape == "(3, 24, 2)"


@pytest.mark.slow
def test_readme_closed_loop_example_runs():
    """The second example: FBFM on the shipped push model at three gains, the same episodes for each, one jit."""
    blocks = _readme_python_blocks()
    assert len(blocks) >= 2, "README.md has no closed-loop example"
    code = blocks[1]
    assert "kps, n = [0.1, 1.0, 10.0], 16" in code
    code = code.replace("kps, n = [0.1, 1.0, 10.0], 16", "kps, n = [0.1, 1.0, 10.0], 2")  # two episodes per gain
    out = io.StringIO()
    namespace: dict = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), namespace)
    rates = [float(v) for v in out.getvalue().strip().strip("[]").split()]
    assert len(rates) == 3 and all(r in (0.0, 0.5, 1.0) for r in rates)
    # Each gain ran the same two episodes (paired): the keys of every block of n are identical.
    keys = namespace["keys"].reshape(3, 2, -1)
    assert bool((keys == keys[:1]).all())
    assert namespace["m"].success.shape == (6,)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_links_resolve(page):
    text = page.read_text()
    # Markdown links resolve from the page's folder; plain `results/...` paths in prose from the root.
    links = [page.parent / t.split("#")[0] for t in LINK.findall(text) if not re.match(r"[a-z]+://|#", t)]
    paths = [ROOT / t for t in re.findall(r"`(results/[^`\s*<>]+)`", text) if "NAME" not in t]
    missing = sorted({str(t) for t in links + paths if not t.exists()})
    assert not missing, f"{page.name} links paths that do not exist: {missing}"
    assert links, f"{page.name} links nothing"


def test_every_record_is_indexed():
    """Each JSON record under results/ (not a store's config.json) has its row and link in the index."""
    index = (ROOT / "docs" / "results_index.md").read_text()
    records = [f for f in (ROOT / "results").rglob("*.json") if f.name != "config.json"]
    assert len(records) > 50
    missing = [str(f.relative_to(ROOT)) for f in records if f"(../{f.relative_to(ROOT).as_posix()})" not in index]
    assert not missing, f"records the index does not link: {missing}"


def _run_folder(src: pathlib.Path, run: str, dest: pathlib.Path) -> pathlib.Path:
    """A run in the writers' coming layout: dest/ holds <run>.json, <run>.csv and the store's files together."""
    shutil.copytree(src / run, dest)
    for suffix in (".json", ".csv"):
        shutil.copy(src / f"{run}{suffix}", dest / f"{dest.name}{suffix}")
    return dest


@pytest.mark.parametrize("layout", ["one-run campaign", "run folder in a campaign"])
def test_campaign_reads_a_run_whose_folder_is_its_store(tmp_path, layout):
    src = ROOT / "results" / "grid_cpu"
    if layout == "one-run campaign":  # results/NAME/NAME.json: `fbfm eval --out results --name NAME`
        name, run = "push_ball_stop", "push_ball_stop"
        folder = _run_folder(src, run, tmp_path / name)
    else:  # results/CAMPAIGN/RUN/RUN.json: `fbfm eval --out results/CAMPAIGN --name RUN`
        name, run = "campaign", "push_ball_stop"
        folder = _run_folder(src, run, tmp_path / name / run)
    assert report_records.campaigns(tmp_path) == [name]  # neither the store nor a run folder is a campaign
    camp = report_records.Campaign(tmp_path, name)
    assert list(camp.runs) == [run]  # the store's config.json is no record
    assert camp.store(run) == "results/" + folder.relative_to(tmp_path).as_posix()
    assert camp.rel(run) == camp.store(run) + f"/{run}.json"
    assert report_records.kind(camp.runs[run]) == "eval" and camp.has(run, ".csv")
    fbfm = next(r for r in camp.csv_rows(run) if (r["task"], r["arch"], r["method"]) == ("push", "joint", "fbfm"))
    assert int(report_records.store_outcomes(folder, "push/joint", "fbfm").sum()) == int(fbfm["successes"])
    assert camp.checkpoints(run) == json.loads((folder / "config.json").read_text())["checkpoints"]


def test_campaign_reads_a_record_beside_its_store():
    """Today's layout: results/<campaign>/<run>.json beside the store <run>/."""
    camp = report_records.Campaign(ROOT / "results", "grid_cpu")
    assert camp.store("push_ball_stop") == "results/grid_cpu/push_ball_stop"
    assert camp.rel("push_ball_stop", ".png") == "results/grid_cpu/push_ball_stop.png"
    assert camp.store("no_such_run") is None
    assert report_records.Campaign(ROOT / "results", "grid").store("push_joint") is None  # the grid kept none


def test_paired_rows_refuse_stores_that_do_not_pair():
    # 100 episodes against 200: episode i is the same draw in both, but the counts differ, so no pairing.
    pair = ("competence_stage1/push_joint_execution1", "competence/push_ball_stop", "push/joint", "sync", "x")
    with pytest.raises(ValueError, match="episodes is 100 and 200"):
        report_records.paired_rows(ROOT / "results", [pair])


def test_paired_rows_count_discordant_episodes():
    """Against itself a store has no discordant episode; against another, the counts are the store's."""
    same = ("grid_cpu/push_ball_stop", "grid_cpu/push_ball_stop", "push/joint", "fbfm", "itself")
    row = report_records.paired_rows(ROOT / "results", [same])[2]
    assert "| +0/-0 | 1 |" in row
    a = report_records.store_outcomes(ROOT / "results" / "grid_cpu" / "push_ball_stop", "push/joint", "fbfm")
    b = report_records.store_outcomes(ROOT / "results" / "jacobian_reuse" / "push", "push/joint", "fbfm")
    pair = ("grid_cpu/push_ball_stop", "jacobian_reuse/push", "push/joint", "fbfm", "reuse")
    row = report_records.paired_rows(ROOT / "results", [pair])[2]
    assert f"| +{int(np.sum(b & ~a))}/-{int(np.sum(a & ~b))} |" in row
    assert f"| {100 * a.mean():.1f} | {100 * b.mean():.1f} |" in row


def test_slot_error_tables_hold_their_records_numbers():
    """docs/findings.md: every outcome split that carries per-slot state errors renders, per cell, one row per
    (kick group, method) whose entries are the record's numbers at 3 decimals, under the record's slot offsets."""
    camp = report_records.Campaign(ROOT / "results", "slot_errors")
    assert camp.runs, "results/slot_errors holds no records"
    for run, record in camp.runs.items():
        text = "\n".join(report_records.split_table(camp, run))
        for cell in record["cells"]:
            header = "| episodes | method | " + " | ".join(str(o) for o in cell["slot_offsets"]) + " |"
            assert header in text, run
            for group, per_method in cell["state_error_slots"].items():
                for m, errors in per_method.items():
                    row = (f"| {group} | {report_records.METHOD_NAMES.get(m, m)} | "
                           + " | ".join(f"{e:.3f}" for e in errors) + " |")
                    assert row in text, (run, group, m)
                    assert len(errors) == len(cell["slot_offsets"])
