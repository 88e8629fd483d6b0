"""The README and docs/ point at the code as `file.py:name`; every such reference names a definition."""
import argparse
import ast
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE_REF = re.compile(r"\b([a-z_]+\.py):([A-Za-z_](?:[\w.]*\w)?)")  # metavla.py:MetaVLA.forward; not file.py::test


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


class _Parsed(Exception):
    pass


@pytest.mark.parametrize("module", ["train", "evaluate", "table1", "bench", "anp", "data"])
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
    assert "default 75000; with --tiny 3000" in helps["max_steps"] and "default 0.0005; with --tiny 0.001" in helps["lr"]
    for recipe in train.RECIPES:
        assert recipe in helps["recipe"]
    assert "5single+1bimanual" in helps["aux"] and "frames or tasks" in helps["target_sampling"]
    assert "5 (gripper x, y, kind, target x, y)" in helps["plan_tokens"]
