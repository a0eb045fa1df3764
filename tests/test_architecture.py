"""The dependency direction of DESIGN §2, checked by walking every module's imports."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "kneeaan"

CORE = {"model", "trajectory", "emg", "hte", "fla", "mpc", "compiled", "units", "errors",
        "config"}
FORBIDDEN_IN_CORE = {"kneeaan.storage", "kneeaan.hardware", "kneeaan.cli", "kneeaan.control",
                     "kneeaan.workflows", "kneeaan.report", "typer", "rich", "h5py",
                     "matplotlib"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _modules():
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).with_suffix("")
        yield ".".join(rel.parts), path


def _hits(imported: set[str], forbidden: set[str]) -> set[str]:
    return {i for i in imported for f in forbidden if i == f or i.startswith(f + ".")}


def test_core_imports_no_io_or_upper_layers():
    for name, path in _modules():
        if name.split(".")[0] in CORE:
            assert not _hits(_imports(path), FORBIDDEN_IN_CORE), (name, path)


def test_nothing_imports_cli():
    for name, path in _modules():
        if not name.startswith("cli") and name != "__main__":
            assert not _hits(_imports(path), {"kneeaan.cli"}), name


def test_hardware_and_control_do_not_import_orchestration():
    upper = {"kneeaan.workflows", "kneeaan.report",
             "kneeaan.cli", "typer", "rich"}
    for name, path in _modules():
        if name.split(".")[0] in {"hardware", "control", "identification"}:
            assert not _hits(_imports(path), upper), name


#: The pure modules of the report package: arrays in, numbers out (no files, figures or
#: orchestration). Only these may be imported from below the report (session_summary).
REPORT_PURE = {"report.metrics", "report.cycles", "report.events", "report.digest",
               "report.progress", "report.sweep"}


def test_report_pure_modules_stay_pure():
    forbidden = {"kneeaan.storage", "kneeaan.workflows", "kneeaan.cli", "kneeaan.hardware",
                 "matplotlib", "h5py", "typer", "rich"}
    forbidden |= {f"kneeaan.{m}" for m in ("report.build", "report.figures", "report.html",
                                           "report.calibration", "report.study")}
    for name, path in _modules():
        if name in REPORT_PURE:
            assert not _hits(_imports(path), forbidden), name


def test_below_the_report_only_its_pure_modules_are_imported():
    allowed = {f"kneeaan.{m}" for m in REPORT_PURE}
    for name, path in _modules():
        if name.split(".")[0] in {"report", "cli"}:
            continue
        used = _hits(_imports(path), {"kneeaan.report"})
        assert used <= allowed, (name, used - allowed)


#: The layers below the workflows (DESIGN §2): none of them may import a workflow.
BELOW_WORKFLOWS = CORE | {"hardware", "control", "identification", "storage", "limits",
                          "exercise", "export", "replay"}


def test_layers_below_do_not_import_workflows():
    for name, path in _modules():
        if name.split(".")[0] in BELOW_WORKFLOWS:
            assert not _hits(_imports(path), {"kneeaan.workflows"}), name


def test_workflows_import_no_rendering():
    """Workflows produce data; figures, HTML and terminal output are the edges' (cli,
    report rendering)."""
    rendering = {"kneeaan.cli", "typer", "rich", "matplotlib"}
    for name, path in _modules():
        if name.startswith("workflows"):
            assert not _hits(_imports(path), rendering), name


def test_no_workflow_module_loose_at_the_top():
    """The top of the package holds the domain's small shared modules; workflows live in
    ``kneeaan/workflows/`` (issue 14's design note)."""
    top = {p.stem for p in PKG.glob("*.py")}
    assert top <= {"__init__", "__main__", "config", "errors", "units", "limits", "model",
                   "trajectory", "exercise", "fla", "hte"}, sorted(top)
