"""Mutation check of the core: does the test suite fail when a deliberate bug is put in?

Each mutation below is one small, plausible bug in a copy of the repository (the package,
its tests and jobs; never the working tree): Hungarian matching replaced by a per-cluster
argmax, the restricted unpickler allowing any global, the store committing a scene before
its files are written, the eigenvector sign fix removed, the kNN graph left unsymmetrised,
the ScanNet reader dropping the last point. For each, a chosen subset of the tests runs
against the copy (``PYTHONPATH`` and the working directory are the copy's, so subprocesses
the tests start use it too); a mutation is *killed* when at least one of them fails. First
the same subsets run on the unmutated copy, which must pass, or the check means nothing.

It prints one JSON line per run and, at the end, a markdown table (the one in README.md's
*Testing* section). The exit status is 1 when a mutation survives, a patch no longer
applies (the code it targets changed: update the mutation), or the unmutated copy fails.

Usage::

    python benchmarks/mutations.py [--only hungarian_argmax,knn_unsymmetrised] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: What the copy needs: the package, the tests and what they run.
COPIED = ("logosp", "tests", "jobs", "pyproject.toml", "README.md")


@dataclass(frozen=True)
class Mutation:
    """Replace ``old`` (which must occur exactly once) by ``new`` in ``path``; then run
    ``tests`` (pytest arguments)."""

    name: str
    what: str
    path: str
    old: str
    new: str
    tests: tuple


MUTATIONS = (
    Mutation(
        "hungarian_argmax", "Hungarian matching replaced by each cluster's argmax class",
        "logosp/evaluation/metrics.py",
        "    rows, cols = linear_sum_assignment(cm, maximize=True)\n"
        "    return {int(r): int(c) for r, c in zip(rows, cols)}",
        "    rows, cols = np.arange(cm.shape[0]), cm.argmax(axis=1)\n"
        "    return {int(r): int(c) for r, c in zip(rows, cols)}",
        ("tests/test_metrics.py",)),
    Mutation(
        "unpickler_any_global", "the restricted unpickler resolves any global",
        "logosp/data/io.py",
        "        if (module, name) not in SAFE_PICKLE_GLOBALS:\n",
        "        if False:\n",
        ("tests/test_untrusted_files.py",)),
    Mutation(
        "store_commit_first", "the store moves a scene's folder into place before writing "
        "its files (commit first)",
        "logosp/data/store.py",
        "                tmp.mkdir()\n"
        "                self._write_scene_files(scene, tmp)\n",
        "                tmp.mkdir()\n",
        ("tests/test_store.py",
         "tests/test_faults.py::test_interleaved_writers_in_threads_never_expose_a_mix",
         "tests/test_faults.py::test_write_between_the_shard_reads_never_exposes_a_mix",
         "tests/test_faults.py::test_disk_full_keeps_the_previous_scene")),
    Mutation(
        "eigvec_sign_unfixed", "the eigenvector sign fix (canonical_sign) removed",
        "logosp/grouping/eigensolvers.py",
        "    U *= signs.astype(U.dtype)[None, :]\n    return U\n",
        "    return U\n",
        ("tests/test_grouping_graph.py", "tests/test_grouping_chebyshev.py")),
    Mutation(
        "knn_unsymmetrised", "the kNN graph left directed (not symmetrised)",
        "logosp/grouping/knn_graph.py",
        "    W = W.maximum(W.T).tocsr()\n",
        "    W = W.tocsr()\n",
        ("tests/test_grouping_graph.py",)),
    Mutation(
        "reader_drops_last_point", "the ScanNet toolkit reader drops the last point",
        "logosp/data/scannet.py",
        "        return Scene(name=scene_id, xyz=vert[:, :3].astype(np.float32),\n"
        "                     rgb=np.round(rgb).astype(np.uint8), labels=labels, frames=frames,",
        "        return Scene(name=scene_id, xyz=vert[:-1, :3].astype(np.float32),\n"
        "                     rgb=np.round(rgb[:-1]).astype(np.uint8),\n"
        "                     labels=None if labels is None else labels[:-1], frames=frames,",
        ("tests/test_readers_scannet.py",)),
)


def _post_store_commit_first(text: str) -> str:
    """The second half of ``store_commit_first``: write the files into the final folder
    after the rename (the first half removed the write into the hidden folder)."""
    old = ("                else:\n"
           "                    os.rename(tmp, final)\n"
           "            except OSError as exc:\n")
    new = ("                else:\n"
           "                    os.rename(tmp, final)\n"
           "                self._write_scene_files(scene, final)\n"
           "            except OSError as exc:\n")
    if text.count(old) != 1:
        raise LookupError("store_commit_first: the rename block of SceneStore.write changed")
    return text.replace(old, new)


_POST = {"store_commit_first": _post_store_commit_first}


def make_copy(dest: Path) -> Path:
    """A copy of the repository at ``dest/main`` with ``dest/shared`` pointing at the real
    ``../shared`` (the tests find the sample data beside the repository)."""
    main = dest / "main"
    main.mkdir(parents=True)
    for name in COPIED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, main / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".*.tmp"))
        else:
            shutil.copy2(src, main / name)
    shared = REPO.parent / "shared"
    if shared.is_dir():
        (dest / "shared").symlink_to(shared)
    return main


def apply(main: Path, m: Mutation) -> None:
    """Apply ``m`` to the copy at ``main``; LookupError when its target text is gone."""
    path = main / m.path
    text = path.read_text()
    if text.count(m.old) != 1:
        raise LookupError(f"{m.name}: the text to mutate occurs {text.count(m.old)} times in "
                          f"{m.path} (expected once): update the mutation")
    text = text.replace(m.old, m.new)
    if m.name in _POST:
        text = _POST[m.name](text)
    path.write_text(text)


def run_tests(main: Path, tests: tuple, timeout: float) -> dict:
    """Run pytest on ``tests`` in the copy; the failed test ids and the counts."""
    xml = main / "junit.xml"
    env = {**os.environ, "PYTHONPATH": str(main), "LOGOSP_NO_PROGRESS": "1"}
    env.pop("CI", None)  # missing infrastructure skips here: the table says what ran
    env.pop("LOGOSP_TEST_COUNTS", None)
    t = time.perf_counter()
    try:
        res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                              f"--junitxml={xml}", *tests], cwd=main, env=env,
                             capture_output=True, text=True, timeout=timeout)
        code, tail = res.returncode, (res.stdout + res.stderr)[-1500:]
    except subprocess.TimeoutExpired:
        code, tail = "timeout", f"pytest ran over {timeout} s"
    out = {"exit": code, "seconds": round(time.perf_counter() - t, 1), "failed": [],
           "passed": 0, "skipped": 0}
    if xml.is_file():
        for case in ET.parse(xml).getroot().iter("testcase"):
            tid = f"{case.get('classname', '').rsplit('.', 1)[-1]}::{case.get('name')}"
            if case.find("failure") is not None or case.find("error") is not None:
                if tid not in out["failed"]:  # a failed call and its teardown: one test
                    out["failed"].append(tid)
            elif case.find("skipped") is not None:
                out["skipped"] += 1
            else:
                out["passed"] += 1
        xml.unlink()
    if code not in (0, 1):
        out["tail"] = tail
    return out


def check_copy_imports_itself(main: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(main)}
    got = subprocess.run([sys.executable, "-c", "import logosp; print(logosp.__file__)"],
                         cwd=main, env=env, capture_output=True, text=True, check=True)
    if not got.stdout.strip().startswith(str(main)):
        raise RuntimeError(f"the copy imports logosp from {got.stdout.strip()}, not {main}")


def table(rows: list) -> str:
    lines = ["| mutation | tests run | result | tests that failed |",
             "| --- | --- | --- | --- |"]
    for r in rows:
        failed = r["failed"]
        shown = ", ".join(f"`{f}`" for f in failed[:4]) + (
            f" and {len(failed) - 4} more" if len(failed) > 4 else "")
        verdict = ("killed" if r["killed"] else "**survived**") + f" ({len(failed)} of " \
                  f"{len(failed) + r['passed']} failed, {r['seconds']:.0f} s)"
        lines.append(f"| {r['what']} (`{r['file']}`) | `{' '.join(r['tests'])}` | {verdict} "
                     f"| {shown or '-'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="", help="comma list of mutation names")
    ap.add_argument("--timeout", type=float, default=1200, help="seconds per pytest run")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copies")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTATIONS if not args.only or m.name in args.only.split(",")]
    unknown = set(filter(None, args.only.split(","))) - {m.name for m in MUTATIONS}
    if unknown:
        ap.error(f"--only: unknown mutation(s) {sorted(unknown)}; known: "
                 f"{[m.name for m in MUTATIONS]}")
    base = Path(tempfile.mkdtemp(prefix="logosp-mutants-"))
    rows, bad = [], 0
    try:
        clean = make_copy(base / "clean")
        check_copy_imports_itself(clean)
        for m in chosen:  # the unmutated copy must pass every subset
            r = run_tests(clean, m.tests, args.timeout)
            print(json.dumps({"mutation": None, "tests": list(m.tests), **r}), flush=True)
            if r["exit"] != 0:
                bad += 1
        for m in chosen:
            main_ = make_copy(base / m.name)
            try:
                apply(main_, m)
            except LookupError as exc:
                print(json.dumps({"mutation": m.name, "error": str(exc)}), flush=True)
                bad += 1
                continue
            r = run_tests(main_, m.tests, args.timeout)
            killed = bool(r["failed"]) or r["exit"] not in (0, 5)
            row = {"mutation": m.name, "what": m.what, "file": m.path, "tests": list(m.tests),
                   "killed": killed, **r}
            print(json.dumps(row), flush=True)
            rows.append(row)
            bad += not killed
            if not args.keep:
                shutil.rmtree(base / m.name, ignore_errors=True)
    finally:
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)
    print(table(rows))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
