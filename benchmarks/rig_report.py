"""Markdown of benchmarks/bench_rig.py's results: rig.md, and the README's marked sections."""

from __future__ import annotations

import json
import re
import statistics
from pathlib import Path

import rig_accuracy
from rig_accuracy import PINOCCHIO_TORSO, TORSO_JOINTS

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
SPLITS = ("tuning", "validation")


def _f(x, nd=2):
    """A number with nd decimals, or an en dash for None."""
    return "–" if x is None else f"{x:.{nd}f}"


def _mean(xs):
    """Mean of the values that are not None, or None."""
    xs = [x for x in xs if x is not None]
    return statistics.fmean(xs) if xs else None


def short_status(s: str, n: int = 60) -> str:
    """A status cut to n characters, without the shared data's folder, pipes escaped for tables."""
    s = str(s).replace(str(DATA / "meshes") + "/", "").replace("|", "/")
    return s if len(s) <= n else s[: n - 1] + "…"


def pinocchio_short(s: str | None) -> str:
    """Pinocchio's recorded status in a few words."""
    if not s:
        return "–"
    s = str(s)
    if s.startswith("ok after welding"):
        return "ok (welded)"
    if s.startswith("ran, skeleton wrong"):
        return "wrong skeleton"
    head = s.split(" (")[0].replace("Aborting.", "").strip().rstrip(".")
    return short_status(head, 36)


# ------------------------------------------------------------------------------------------ numbers

def _lm(e: dict, who: str):
    """An entry's mean landmark error for 'ours' or 'pinocchio', or None."""
    return ((e.get("accuracy") or {}).get("landmarks") or {}).get(who, {}).get("mean")


def _cd(e: dict, who: str):
    """An entry's CD-J2J for 'ours' or 'pinocchio', or None."""
    return ((e.get("accuracy") or {}).get("cd_j2j") or {}).get(who)


def group_stats(entries: list[dict]) -> dict:
    """Counts and means over some characters' entries: correct outcomes, refusals, crashes, doubts,
    landmark error and CD-J2J (ours, and ours beside Pinocchio where both exist), time ratio."""
    lm_pairs = [(_lm(e, "ours"), _lm(e, "pinocchio")) for e in entries
                if _lm(e, "ours") is not None and _lm(e, "pinocchio") is not None]
    cd_pairs = [(_cd(e, "ours"), _cd(e, "pinocchio")) for e in entries
                if _cd(e, "ours") is not None and _cd(e, "pinocchio") is not None]
    ratios = [e["ratio_warm_pinocchio"] for e in entries if e.get("ratio_warm_pinocchio") is not None]
    pin = [e.get("pinocchio_correct") for e in entries if e.get("pinocchio_correct") is not None]
    lm = [_lm(e, "ours") for e in entries if _lm(e, "ours") is not None]
    cd = [_cd(e, "ours") for e in entries if _cd(e, "ours") is not None]
    return {
        "characters": len(entries), "correct": sum(bool(e.get("correct")) for e in entries),
        "rigged": sum(e["status"] == "ok" for e in entries),
        "refused": sum(e["status"].startswith("refused") for e in entries),
        "crashed": sum(not (e["status"] == "ok" or e["status"].startswith("refused")) for e in entries),
        "doubts": sum(len(e.get("doubts") or []) for e in entries),
        "landmark_n": len(lm), "landmark_mean": _mean(lm),
        "landmark_paired_n": len(lm_pairs), "landmark_paired_ours": _mean(p[0] for p in lm_pairs),
        "landmark_paired_pinocchio": _mean(p[1] for p in lm_pairs),
        "cd_j2j_n": len(cd), "cd_j2j_mean": _mean(cd),
        "cd_j2j_paired_n": len(cd_pairs), "cd_j2j_paired_ours": _mean(p[0] for p in cd_pairs),
        "cd_j2j_paired_pinocchio": _mean(p[1] for p in cd_pairs),
        "time_ratio_n": len(ratios), "time_ratio_mean": _mean(ratios),
        "pinocchio_records": len(pin), "pinocchio_correct": sum(bool(p) for p in pin),
    }


def summarise(res: dict) -> list[dict]:
    """Summary rows: per split, one per category (in the order met) and one for the split; then one
    over all characters."""
    rows = []
    entries = list(res["meshes"].values())
    for split in SPLITS:
        mine = [e for e in entries if e.get("split") == split]
        if not mine:
            continue
        cats = list(dict.fromkeys(e.get("category") for e in mine))
        for cat in cats:
            rows.append({"split": split, "category": cat,
                         **group_stats([e for e in mine if e.get("category") == cat])})
        rows.append({"split": split, "category": "all", **group_stats(mine)})
    rows.append({"split": "all", "category": "all", **group_stats(entries)})
    return rows


def summary_line(res: dict) -> str:
    """One sentence: correct outcomes per split, mean landmark error and CD-J2J per split, and time
    against Pinocchio overall."""
    parts = []
    rows = {(r["split"], r["category"]): r for r in res.get("summary_rows") or summarise(res)}
    for split in SPLITS:
        r = rows.get((split, "all"))
        if not r:
            continue
        txt = f"{split}: {r['correct']}/{r['characters']} correct"
        if r["landmark_n"]:
            txt += f", landmark error {r['landmark_mean']:.2f} % ({r['landmark_n']})"
            if r["landmark_paired_n"]:
                txt += (f" [vs Pinocchio {r['landmark_paired_ours']:.2f} / {r['landmark_paired_pinocchio']:.2f} %"
                        f" on {r['landmark_paired_n']}]")
        if r["cd_j2j_n"]:
            txt += f", CD-J2J {r['cd_j2j_mean']:.2f} % ({r['cd_j2j_n']})"
            if r["cd_j2j_paired_n"]:
                txt += (f" [vs Pinocchio {r['cd_j2j_paired_ours']:.2f} / {r['cd_j2j_paired_pinocchio']:.2f} %"
                        f" on {r['cd_j2j_paired_n']}]")
        parts.append(txt)
    r = rows.get(("all", "all"))
    if r and r["time_ratio_n"]:
        parts.append(f"warm/Pinocchio time {r['time_ratio_mean']:.2f}× over the {r['time_ratio_n']} "
                     "characters where it ran")
    return "; ".join(parts) + "." if parts else ""


# ------------------------------------------------------------------------------------------- tables

def summary_table(res: dict) -> str:
    """The per-category and overall rows, tuning and validation apart."""
    out = ["| split | category | characters | correct | refused / crashed | doubts | landmark % (n) "
           "| landmark ours / Pinocchio % (n) | CD-J2J % (n) | CD-J2J ours / Pinocchio % (n) | warm/Pinocchio (n) "
           "| Pinocchio correct |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res.get("summary_rows") or summarise(res):
        bold = "**" if r["category"] == "all" else ""

        def pair(key):
            n = r[f"{key}_paired_n"]
            return f"{_f(r[f'{key}_paired_ours'])} / {_f(r[f'{key}_paired_pinocchio'])} ({n})" if n else "–"

        out.append("| " + " | ".join([
            f"{bold}{r['split']}{bold}", f"{bold}{r['category']}{bold}", str(r["characters"]),
            f"{bold}{r['correct']}/{r['characters']}{bold}", f"{r['refused']} / {r['crashed']}", str(r["doubts"]),
            f"{_f(r['landmark_mean'])} ({r['landmark_n']})" if r["landmark_n"] else "–", pair("landmark"),
            f"{_f(r['cd_j2j_mean'])} ({r['cd_j2j_n']})" if r["cd_j2j_n"] else "–", pair("cd_j2j"),
            f"{_f(r['time_ratio_mean'])} ({r['time_ratio_n']})" if r["time_ratio_n"] else "–",
            f"{r['pinocchio_correct']}/{r['pinocchio_records']}" if r["pinocchio_records"] else "–"]) + " |")
    return "\n".join(out)


def characters_table(res: dict) -> str:
    """One row per character: outcome, doubts, accuracy, time, beside Pinocchio's."""
    out = ["| character | category | source | split | status | correct | doubts | landmarks mean / max % "
           "| CD-J2J % | warm s | Pinocchio | P landmarks % | P CD-J2J % | P s | warm/P |",
           "|---|---|---|---|---|:-:|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    for name, e in res["meshes"].items():
        lm = ((e.get("accuracy") or {}).get("landmarks") or {})
        ours, pin = lm.get("ours"), lm.get("pinocchio")
        warm = (e.get("warm") or {}).get("median_timings_s", {}).get("total")
        p = e.get("pinocchio") or {}
        out.append("| " + " | ".join([
            name, str(e.get("category")), str(e.get("source")), str(e.get("split")), short_status(e["status"], 70),
            "✓" if e.get("correct") else "✗", str(len(e.get("doubts") or [])) if e["status"] == "ok" else "–",
            f"{_f(ours['mean'])} / {_f(ours['max'])}" if ours else "–", _f(_cd(e, "ours")), _f(warm),
            pinocchio_short(p.get("status")), _f(pin["mean"]) if pin else "–", _f(_cd(e, "pinocchio")),
            _f(p.get("wall_s")) if rig_accuracy.pinocchio_ran(p) else "–", _f(e.get("ratio_warm_pinocchio"))]) + " |")
    return "\n".join(out)


def doubts_list(res: dict) -> str:
    """A bullet per rigged character with doubts."""
    lines = [f"- {n}: " + "; ".join(str(d).replace("|", "/") for d in e["doubts"])
             for n, e in res["meshes"].items() if e.get("doubts")]
    return "\n".join(lines) if lines else "No rig reported a doubt."


def timings_table(res: dict) -> str:
    """Warm, first-call and cold-CLI times and memory per character, beside Pinocchio's."""
    rows = ["| mesh | verts | status | warm total s | warm CPU s | load | discretize | embed | refine | skin "
            "| first call s | cold CLI s | CLI empty cache s | peak MB (1 rig / warm) | CLI peak MB (largest / all) "
            "| Pinocchio s | Pinocchio MB | warm/P | cold/P |",
            "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in res["meshes"].items():
        w, c, p = m["warm"], m.get("cli") or {}, m["pinocchio"]
        mt = w.get("median_timings_s", {})
        er = c.get("empty_cache_run") or {}
        cold = c.get("cache_warm") or []
        cli = _f(c.get("median_wall_s")) + ("" if all(cold) else f" ({sum(not w for w in cold)} compiled)")
        ran = rig_accuracy.pinocchio_ran(p)
        rows.append("| " + " | ".join([
            name, str(w.get("n_input_vertices", "–")), short_status(m["status"], 40),
            _f(mt.get("total")), _f(w.get("median_cpu_s")), _f(mt.get("load")), _f(mt.get("discretize")),
            _f(mt.get("embed")), _f(mt.get("refine")), _f(mt.get("skin")), _f(w.get("first_call_s")),
            cli if c else "–", _f(er.get("wall_s")),
            f"{_f(w.get('peak_rss_first_mb'), 0)} / {_f(w.get('peak_rss_warm_mb'), 0)}",
            f"{_f(c.get('peak_rss_mb'), 0)} / {_f(c.get('tree_peak_mb'), 0)}",
            _f(p.get("wall_s")) if ran else "–", _f(p.get("peak_rss_mb"), 0) if ran else "–",
            _f(m.get("ratio_warm_pinocchio")), _f(m.get("ratio_cold_pinocchio"))]) + " |")
    return "\n".join(rows)


def accuracy_tables(res: dict) -> str:
    """Landmark and torso errors per rule-rigged character (ours and Pinocchio's), per landmark, and
    CD-J2J per artist-rigged character."""
    acc = {n: m["accuracy"]["landmarks"] for n, m in res["meshes"].items()
           if (m.get("accuracy") or {}).get("landmarks")}
    rows = []
    if acc:
        rows += ["| mesh | convention | landmarks | ours mean % | ours max % | Pinocchio mean % | Pinocchio max % "
                 "| torso: spine / chest / neck / head % (mean) | Pinocchio torso: back / shoulders / head % (mean) |",
                 "|---|---|---:|---:|---:|---:|---:|---|---|"]
        for n, a in acc.items():
            o, p = a.get("ours") or {}, a.get("pinocchio") or {}
            torso, ptorso = "–", "–"
            if a.get("torso"):
                torso = " / ".join(_f(a["torso"][j]) for j in TORSO_JOINTS) + f" ({_f(a['torso_mean'])})"
            if a.get("pinocchio_torso"):
                ptorso = (" / ".join(_f(a["pinocchio_torso"][j]) for j in PINOCCHIO_TORSO)
                          + f" ({_f(a['pinocchio_torso_mean'])})")
            rows.append(f"| {n} | {a['convention']} | {len(a['landmarks'])} | {_f(o.get('mean'))} | "
                        f"{_f(o.get('max'))} | {_f(p.get('mean'))} | {_f(p.get('max'))} | {torso} | {ptorso} |")
        lms = json.loads((DATA / "landmarks.json").read_text())["landmarks"]
        rows += ["", "Per landmark, error in % of the mesh height, ours / Pinocchio:", "",
                 "| landmark | " + " | ".join(acc) + " |", "|---|" + "---:|" * len(acc)]
        for lm in lms:
            cells = []
            for a in acc.values():
                o = (a.get("ours") or {}).get("per_landmark", {}).get(lm)
                p = (a.get("pinocchio") or {}).get("per_landmark", {}).get(lm)
                cells.append("–" if o is None and p is None else f"{_f(o)} / {_f(p)}")
            rows.append(f"| {lm} | " + " | ".join(cells) + " |")
        rows += ["", "Error = |joint - ground truth| / (mesh Y extent) × 100. Pinocchio joints mapped by anatomy "
                 "(its \"l\" joints lie at -X, the character's right).", ""]
    cds = {n: m for n, m in res["meshes"].items() if (m.get("accuracy") or {}).get("cd_j2j")}
    if cds:
        rows += ["| character | split | artist joints (weighted / all) | our joints | CD-J2J ours % | Pinocchio % |",
                 "|---|---|---:|---:|---:|---:|"]
        for n, m in cds.items():
            c = m["accuracy"]["cd_j2j"]
            rows.append(f"| {n} | {m.get('split')} | {c['gt_joints']} / {c['gt_joints_all']} | "
                        f"{c.get('ours_joints', '–')} | {_f(c.get('ours'))} | {_f(c.get('pinocchio'))} |")
        rows += ["", "CD-J2J (RigNet's): (mean distance from each predicted joint to the nearest artist joint + mean "
                 "distance from each artist joint to the nearest predicted joint) / 2, in % of the mesh's largest "
                 "bounding-box extent; artist joints without skin weight (IK and pole joints) left out; Pinocchio: "
                 "its 18 joints."]
    return "\n".join(rows) if rows else "(no character with a ground-truth rig was benchmarked)"


# ------------------------------------------------------------------------------------------ documents

def render_markdown(res: dict) -> dict:
    """The report's sections as markdown: head, summary, characters, doubts, timings, accuracy, sanity."""
    mi = res["machine"]
    head = (f"Machine: {mi['cpu']}, {mi['cores']} cores, Python {mi['python']}, jax {mi['versions'].get('jax')}, "
            f"diffrig {mi['versions'].get('diffrig')} (git {mi['git'].get('commit')}"
            + (f", modified: {', '.join(mi['git']['modified_src'])}" if mi['git'].get('modified_src') else "")
            + f"; sources {', '.join(sorted({m['warm'].get('src_sha', '?') for m in res['meshes'].values()}))}"
            + f"); load average at start {mi['loadavg_start'][0]:.2f}, end {mi.get('loadavg_end', [0])[0]:.2f}. "
            + ("Quick run: 1 timed run, no CLI. " if res["quick"] else "")
            + ("No CLI runs. " if res.get("no_cli") and not res["quick"] else "")
            + "".join(f"Rerun later (load average {r['machine']['loadavg_start'][0]:.2f} at its start, "
                      f"{r['machine']['loadavg_end'][0]:.2f} at its end): {', '.join(r['meshes'])}. "
                      for r in res.get("reruns", [])))
    summary = summary_table(res) + (
        "\n\nCorrect: a humanoid rigged, a non-humanoid (or an armless walker) refused with a message; the open "
        "half-bodies may be either. Landmark error: % of the mesh height, on the rule rigs (MakeHuman shapes, "
        "CesiumMan); CD-J2J: % of the largest bounding-box extent, on the artists' rigs; \"ours / Pinocchio\": both "
        "on the characters where Pinocchio rigs too. Pinocchio correct: its recorded outcome judged the same way "
        "(a crash is never correct).")
    characters = characters_table(res) + (
        "\n\nwarm s: median of the timed `diffrig.rig` calls (skinning included); P: Pinocchio's recorded run "
        "(`../shared/baselines/pinocchio`), its landmark error and CD-J2J from its skeleton.out.")
    sanity = [f"- {n}: " + "; ".join(m["sanity"]) for n, m in res["meshes"].items() if m.get("sanity")]
    timings = timings_table(res) + "\n\n" + (
        f"Warm: median of {res['runs']} `diffrig.rig` calls in a process that has already rigged the mesh once "
        "(each building its own search trees; stage columns are medians of `Rig.timings_s`; warm CPU: median "
        "process CPU time of those calls, all threads, which shows when the wall time was inflated by other load "
        "on the machine); first call: the compiling call in a fresh process (library default, no persistent "
        f"cache). Cold CLI: median wall time of {res['runs']} `diffrig rig MESH -o DIR` processes using the "
        f"persistent JAX compilation cache ({res.get('cache_dir')}, with the refinement's ahead-of-time copy "
        "beside it; \"(k compiled)\" marks runs that added cache entries, i.e. found the cache cold; no mark: the "
        "cache was warm for every run). CLI empty cache: one such process with an empty, private cache (a "
        "first-ever start, which compiles). Peak MB: VmHWM of a fresh process that imports diffrig and rigs once "
        "/ of the warmed process over the timed runs (high-water mark reset in between); CLI peak: the largest "
        "single process (ru_maxrss from wait4: the command or its solver child) / the command and its child "
        "together (their resident memory summed, sampled every 10 ms). Pinocchio: its recorded `AttachWeights` "
        "process (embedding and bone-heat skinning, as diffrig's totals include its own bone heat; measured "
        "single-threaded on another 2-core machine), where it ran.")
    return {"head": head, "summary": summary, "characters": characters, "doubts": doubts_list(res),
            "timings": timings, "accuracy": accuracy_tables(res),
            "sanity": "\n".join(sanity) if sanity else (
                "All embedded skeletons pass the plausibility checks (left at +X, spine and limbs ordered bottom "
                "to top, feet at the bottom, inner joints inside the mesh).")}


def write_markdown(res: dict, path: Path, sheet: str | None = None) -> dict:
    """Write rig.md (with the contact sheet `sheet`, a path relative to it, where given); the sections."""
    s = render_markdown(res)
    text = ("# diffrig rig benchmark\n\n" + s["head"] + "\n\n" + (res.get("summary") or "") + "\n\n"
            + "## Summary\n\n" + s["summary"] + "\n\n## Characters\n\n" + s["characters"] + "\n\n"
            + (f"![front and side view of every character with its skeleton]({sheet})\n\n" if sheet else "")
            + "## Doubts\n\n" + s["doubts"] + "\n\n## Timings\n\n" + s["timings"] + "\n\n## Accuracy\n\n"
            + s["accuracy"] + "\n\n## Sanity checks\n\n" + s["sanity"] + "\n")
    Path(path).write_text(text)
    return s


def replace_between_markers(text: str, tag: str, content: str) -> tuple[str, bool]:
    """Replace what lies between `<!-- bench:TAG -->` and `<!-- /bench:TAG -->`; (text, whether found)."""
    pat = re.compile(r"(<!-- bench:%s -->)(.*?)(<!-- /bench:%s -->)" % (tag, tag), re.DOTALL)
    if not pat.search(text):
        return text, False
    return pat.sub(lambda m: m.group(1) + "\n" + content.strip() + "\n" + m.group(3), text, count=1), True


def marked_documents() -> list[Path]:
    """The documents whose `<!-- bench:TAG -->` sections the benchmarks keep: README.md and docs/*.md."""
    return [p for p in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))] if p.exists()]


def replace_in_documents(tag: str, content: str) -> list[Path]:
    """Replace the `tag` section in every marked document that has it; the documents changed."""
    changed = []
    for doc in marked_documents():
        text, ok = replace_between_markers(doc.read_text(), tag, content)
        if ok:
            doc.write_text(text)
            changed.append(doc)
    return changed


def update_readme(sections: dict, summary: str = "", timings: bool = True) -> bool:
    """Replace the timings (if `timings`), accuracy and characters sections between their markers,
    in README.md or docs/*.md (each only where its markers exist); False if none was found."""
    done = []
    parts = (("timings", (summary + "\n\n" if summary else "") + sections["timings"]),
             ("accuracy", sections["accuracy"]),
             ("characters", sections["summary"] + "\n\n" + sections["characters"]))
    for tag, content in parts[0 if timings else 1:]:
        if replace_in_documents(tag, content):
            done.append(tag)
    if not done:
        print("--readme: no <!-- bench:timings / accuracy / characters --> markers in README.md or docs/")
        return False
    print(f"--readme: replaced {', '.join(done)}")
    return True
