"""The README and docs/ point at the code as `file.py:name`; every such reference names a definition. The code
and the docs cite sections as `(docs/design.md, "The KL weight")`, `(toy_curriculum.py, "Plans")` or, inside one
file, `(section "Plans")`; every such citation names a heading that is there. And the code reads in one layout:
no line of a .py file is longer than 120 characters, and no module imports, however late, one that imports it."""
import argparse
import ast
import bisect
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE_REF = re.compile(r"\b([a-z_]+\.py):([A-Za-z_](?:[\w.]*\w)?)")  # metavla.py:MetaVLA.forward; not file.py::test
# A section cited by its heading: (docs/design.md, "X"), docs/design.md ("X"), docs/design.md "X";
# (toy_curriculum.py, "X") for a section of code; (section "X") for one of the citing file itself
DOC_SECTION = re.compile(r"\b(docs/[\w-]+\.md)\)?,?\s*\(?\"([^\"]+)\"")
CODE_SECTION = re.compile(r"\b([a-z_0-9]+\.py),\s*\"([^\"]+)\"")
OWN_SECTION = re.compile(r"\bsection \"([^\"]+)\"")
RULE = re.compile(r"#\s*-{20,}\s*$")  # the line above a section header of code


def definitions(file: Path) -> set:
    """Dotted names defined in a module: functions, classes, their methods and attributes, module constants."""
    names = set()

    def walk(body, prefix):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(prefix + node.name)
                if isinstance(node, ast.ClassDef):
                    walk(node.body, prefix + node.name + ".")
            elif isinstance(node, ast.Assign):
                names.update(prefix + t.id for t in node.targets if isinstance(t, ast.Name))
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                names.add(prefix + node.target.id)
    walk(ast.parse(file.read_text()).body, "")
    return names


def references():
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for n, line in enumerate(doc.read_text().splitlines(), 1):
            for file, name in CODE_REF.findall(line):
                if file == "file.py":  # the prose's name for the form itself
                    continue
                yield f"{doc.relative_to(ROOT)}:{n}", file, name


def test_every_file_and_name_reference_resolves():
    found = list(references())
    assert len(found) > 40  # the walkthrough and the README's tables are made of them
    known = {}
    broken = []
    for where, file, name in found:
        path = ROOT / file
        if not path.exists():
            broken.append(f"{where}: {file} does not exist")
            continue
        known.setdefault(file, definitions(path))
        if name not in known[file]:
            broken.append(f"{where}: {file} defines no {name}")
    assert not broken, "\n".join(broken)


def test_the_resolver_catches_a_stale_name(tmp_path):
    code = tmp_path / "m.py"
    code.write_text("X = 1\nclass A:\n    y: int = 0\n    def f(self):\n        pass\ndef g():\n    pass\n")
    assert definitions(code) == {"X", "A", "A.y", "A.f", "g"}
    assert CODE_REF.findall("see `m.py:A.f`, `m.py:g` and tests/t.py::test_x.") == [("m.py", "A.f"), ("m.py", "g")]


def headings(file: Path) -> list:
    """A file's section titles without their numbering: Markdown headings ("## 1. Seeing: ..." -> "Seeing: ..."),
    or, in Python, the comment line under each `# -----` rule ("# 5. Banks (paper ...)" -> "Banks (paper ...)")."""
    lines = file.read_text().splitlines()
    if file.suffix == ".md":
        titles = [line.lstrip("#").strip() for line in lines if line.startswith("#")]
    else:
        titles = [after.strip().lstrip("#").strip() for line, after in zip(lines, lines[1:])
                  if RULE.match(line.strip())]
    return [re.sub(r"^\d+\.\s+", "", t) for t in titles]


def names_section(title: str, name: str) -> bool:
    """A citation names a heading by the heading itself or by the words before its colon or bracket:
    "Seeing" names "Seeing: stage 0 and a frozen tower", "Plans" names "Plans (toy world): ..."."""
    return title == name or title.startswith((name + ":", name + " ("))


def joined(file: Path) -> tuple:
    """The file's text with its lines joined by spaces (a Python comment's `#` dropped), so that a citation that
    wraps is read whole; and the offset at which each line starts, for the line numbers of what is found."""
    parts, starts, at = [], [], 0
    for line in file.read_text().splitlines():
        text = re.sub(r"^\s*#\s?", "", line) if file.suffix == ".py" else line
        starts.append(at)
        parts.append(text)
        at += len(text) + 1
    return " ".join(parts), starts


def section_citations(root: Path, files: list):
    """(where, cited file, section) for every section citation in `files`."""
    for file in files:
        text, starts = joined(file)

        def where(m):
            return f"{file.relative_to(root)}:{bisect.bisect_right(starts, m.start())}"

        for m in DOC_SECTION.finditer(text):
            yield where(m), m.group(1), m.group(2)
        for m in CODE_SECTION.finditer(text):
            yield where(m), m.group(1), m.group(2)
        for m in OWN_SECTION.finditer(text):
            yield where(m), str(file.relative_to(root)), m.group(1)


def broken_section_citations(root: Path, files: list) -> tuple:
    """-> (citations found, the ones that name no heading of their file, each as one line)."""
    found, broken, titles = list(section_citations(root, files)), [], {}
    for where, cited, name in found:
        name = " ".join(name.split())  # a citation wrapped across lines
        path = root / cited
        if not path.is_file():
            broken.append(f"{where}: cites {cited}, which does not exist")
            continue
        titles.setdefault(cited, headings(path))
        if not any(names_section(t, name) for t in titles[cited]):
            broken.append(f"{where}: {cited} has no section {name!r}")
    return found, broken


def cited_files(root: Path) -> list:
    return [root / "README.md", *sorted((root / "docs").glob("*.md")), *sorted(root.glob("*.py")),
            *sorted(p for p in (root / "tests").glob("*.py") if p.name != Path(__file__).name)]


def test_every_section_citation_names_a_heading():
    found, broken = broken_section_citations(ROOT, cited_files(ROOT))
    assert len(found) > 20  # the code's comments cite docs/design.md and docs/tiny_run.md throughout
    assert not broken, "\n".join(broken)


def test_a_dangling_section_citation_fails(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "d.md").write_text("# D\n\n## The KL weight\n\n## 1. Seeing: stage 0\n")
    (tmp_path / "c.py").write_text("# ----------------------------------------\n# Plans (toy world): what is named\n")
    code = tmp_path / "m.py"
    code.write_text('"""As docs/d.md ("The KL weight") and (docs/d.md, "Seeing") say; see (c.py, "Plans")."""\n'
                    '# wrapped: (docs/d.md,\n#   "The KL weight")\n'
                    'X = 1  # (docs/d.md, "The KL") (c.py, "Stage 0") (docs/e.md, "A") (section "Plans")\n')
    found, broken = broken_section_citations(tmp_path, [code])
    assert len(found) == 8
    assert broken == ["m.py:4: docs/d.md has no section 'The KL'", "m.py:4: cites docs/e.md, which does not exist",
                      "m.py:4: c.py has no section 'Stage 0'", "m.py:4: m.py has no section 'Plans'"]


class _Parsed(Exception):
    pass


@pytest.mark.parametrize("module", ["train", "evaluate", "table1", "controls", "bench", "anp", "data"])
def test_every_flag_says_what_it_does(module, monkeypatch):
    """--help teaches: each flag of each command has a line of its own, not only its default."""
    seen = []

    def capture(self, *args, **kwargs):
        seen.append(self)
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", capture)
    with pytest.raises(_Parsed):
        importlib.import_module(module).main([])
    flags = [a for a in seen[0]._actions if a.option_strings and a.dest != "help"]
    assert flags
    for action in flags:
        text = (action.help or "").split("(default")[0].strip()
        assert len(text) > 10, f"{module}.py {action.option_strings[0]}: {action.help!r}"


def test_train_help_shows_the_tiny_defaults_and_the_choices():
    import train

    helps = {a.dest: a.help for a in train.build_parser()._actions}
    assert "default 75000; with --tiny 3000" in helps["max_steps"]
    assert "default 0.0005; with --tiny 0.001" in helps["lr"]
    for recipe in train.RECIPES:
        assert recipe in helps["recipe"]
    assert "5single+1bimanual" in helps["aux"] and "frames or tasks" in helps["target_sampling"]
    assert "5 (gripper x, y, kind, target x, y)" in helps["plan_tokens"]


# ---------------------------------------------------------------------------------------------------
# The code's layout

MAX_LINE = 120  # characters per line of every .py file, tests included


def python_files(root: Path) -> list:
    return [*sorted(root.glob("*.py")), *sorted((root / "tests").glob("*.py"))]


def long_lines(root: Path, files: list) -> list:
    """'file:line: N characters' for every line of `files` longer than MAX_LINE."""
    return [f"{file.relative_to(root)}:{n}: {len(line)} characters"
            for file in files for n, line in enumerate(file.read_text().splitlines(), 1) if len(line) > MAX_LINE]


def test_no_python_line_is_longer_than_120_characters():
    files = python_files(ROOT)
    assert len(files) > 20
    assert not long_lines(ROOT, files), "\n".join(long_lines(ROOT, files))


def test_the_line_check_names_each_long_line(tmp_path):
    (tmp_path / "m.py").write_text("x = 1\n" + "y = '" + "a" * 115 + "'\n" + "z = '" + "a" * 114 + "'\n")
    assert long_lines(tmp_path, [tmp_path / "m.py"]) == ["m.py:2: 121 characters"]


def project_imports(root: Path) -> dict:
    """{module: the modules of root/*.py it imports anywhere in its code, a function's late import too}."""
    modules = {p.stem: p for p in root.glob("*.py")}
    graph = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found.add(node.module.split(".")[0])
        graph[name] = sorted(found & set(modules) - {name})
    return graph


def import_cycle(graph: dict) -> list | None:
    """A cycle of imports, [a, b, ..., a], or None (depth first, modules and their imports in sorted order)."""
    done, path = set(), []

    def visit(name):
        path.append(name)
        for child in graph[name]:
            if child in path:
                return path[path.index(child):] + [child]
            if child not in done and (cycle := visit(child)):
                return cycle
        done.add(path.pop())
        return None

    for name in sorted(graph):
        if name not in done and (cycle := visit(name)):
            return cycle
    return None


def test_no_module_imports_one_that_imports_it():
    """train.py runs evaluate.py's rollouts and evaluate.py redraws a run's memory: both build on run_data.py, which
    imports neither, so that each reads without the other."""
    graph = project_imports(ROOT)
    assert {"run_data", "evaluate"} <= set(graph["train"]) and "run_data" in graph["evaluate"]
    assert "train" not in graph["evaluate"] + graph["toy_controls"] + graph["run_data"]
    assert import_cycle(graph) is None, " -> ".join(import_cycle(graph))


def test_the_cycle_check_finds_a_late_import_cycle(tmp_path):
    (tmp_path / "a.py").write_text("import b\nimport numpy\n")
    (tmp_path / "b.py").write_text("def f():\n    import c\n")
    (tmp_path / "c.py").write_text("from a import x\n")
    (tmp_path / "d.py").write_text("import a\nimport d\n")
    graph = project_imports(tmp_path)
    assert graph == {"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"]}
    assert import_cycle(graph) == ["a", "b", "c", "a"]
    (tmp_path / "c.py").write_text("x = 1\n")
    assert import_cycle(project_imports(tmp_path)) is None
