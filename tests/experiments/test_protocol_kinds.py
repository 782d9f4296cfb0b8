"""Protocol files of every kind: one check, one dispatching loader, JSON Schemas, TOML lines."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st

from impep.experiments.active_perception import SessionProtocol
from impep.experiments.presentation.vr_trials import FreeViewingProtocol
from impep.experiments.protocol import (
    Protocol,
    protocol_kind,
    resolve_protocol_path,
    shipped_protocols,
)
from impep.experiments.protocol_kinds import (
    ProtocolProblem,
    check_protocol,
    load_any_protocol,
    protocol_schemas,
    schema_file_name,
    toml_line,
)
from impep.models.errors import ProtocolError

SCHEMAS = Path(__file__).resolve().parents[2] / "protocols" / "schemas"
MODEL = {"psychophysics": Protocol, "free-viewing-vr": FreeViewingProtocol,
         "active-perception": SessionProtocol}


def _impep(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "impep.experiments.cli", *args],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("name", shipped_protocols())
def test_every_shipped_protocol_checks_loads_and_validates_against_its_schema(name):
    kind = protocol_kind(name)
    result = check_protocol(name)
    assert not isinstance(result, ProtocolProblem), str(result)
    assert result[0] == kind and isinstance(result[1], MODEL[kind])
    assert isinstance(load_any_protocol(name), MODEL[kind])
    path = resolve_protocol_path(name)
    text = path.read_text(encoding="utf-8")
    assert text.splitlines()[0] == f"#:schema ./schemas/{schema_file_name(kind)}"
    schema = json.loads((SCHEMAS / schema_file_name(kind)).read_text())
    jsonschema.Draft7Validator.check_schema(schema)
    data = tomllib.loads(text)
    assert list(jsonschema.Draft7Validator(schema).iter_errors(data)) == []
    data["no_such_field"] = 1  # what the loader refuses, the schema refuses too
    assert not jsonschema.Draft7Validator(schema).is_valid(data)


def test_the_shipped_schema_files_are_those_the_models_give():
    """protocols/schemas/ is regenerated (impep protocol schema --out protocols/schemas)."""
    for kind, schema in protocol_schemas().items():
        shipped = json.loads((SCHEMAS / schema_file_name(kind)).read_text())
        assert shipped == schema, f"{schema_file_name(kind)} is stale: regenerate it"
    assert sorted(p.name for p in SCHEMAS.iterdir()) == sorted(
        schema_file_name(k) for k in MODEL)


def test_a_bad_field_is_reported_with_its_toml_line(tmp_path):
    text = resolve_protocol_path("prerun-ambiguity").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("spacing_deg = 6.5", "spacing = 6.5"))
    line = bad.read_text().splitlines().index("spacing = 6.5") + 1
    problem = check_protocol(bad)
    assert isinstance(problem, ProtocolProblem)
    assert (problem.line, problem.field) == (line, "stimulus.visual.params.spacing")
    assert str(problem).startswith(f"{bad}:{line}: stimulus.visual.params.spacing: not a "
                                   "parameter of impep.stimuli.gratings.ApertureArrayParams")
    session = tmp_path / "session.toml"
    session_text = resolve_protocol_path("impep-session-2").read_text()
    assert "\nseconds = " in session_text
    lines = session_text.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("seconds = "))
    lines[at] = "seconds = -3"
    session.write_text("\n".join(lines) + "\n")
    problem = check_protocol(session)
    assert (problem.line, problem.field) == (at + 1, "seconds")


def test_a_syntax_error_gives_its_line_and_an_unknown_file_no_line(tmp_path):
    broken = tmp_path / "broken.toml"
    broken.write_text('name = "x"\n[timing\n')
    problem = check_protocol(broken)
    assert problem.line == 2 and problem.field is None and "TOML syntax" in problem.reason
    missing = check_protocol(tmp_path / "missing.toml")
    assert missing.line is None and "no such protocol file" in missing.reason
    with pytest.raises(ProtocolError, match="no such protocol file"):
        load_any_protocol(tmp_path / "missing.toml")


def test_toml_line_follows_tables_arrays_of_tables_and_multiline_strings():
    doc = "\n".join([
        'name = "x"',                          # 1
        'text = """',                          # 2
        'fake = 1',                            # 3 (inside the string)
        '"""',                                 # 4
        '[stimulus.visual]',                   # 5
        'params.period_deg = 1.1',             # 6 (dotted key)
        '[[trials]]',                          # 7
        'scene = "a"',                         # 8
        '[[trials]]',                          # 9
        '"scene" = "b"',                       # 10 (quoted key)
        '[[scenes.office.objects]]',           # 11
        'x = 1',                               # 12
        '[[scenes.office.objects]]',           # 13
        'x = 2',                               # 14
        '[scenes.office.room]',                # 15
        'width_m = 4',                         # 16
    ])
    assert toml_line(doc, ("name",)) == 1
    assert toml_line(doc, ("fake",)) is None
    assert toml_line(doc, ("stimulus", "visual", "params", "period_deg")) == 6
    assert toml_line(doc, ("stimulus", "visual", "generator")) == 5  # missing: its table
    assert toml_line(doc, ("trials", 0, "scene")) == 8
    assert toml_line(doc, ("trials", 1, "scene")) == 10
    assert toml_line(doc, ("trials", 1, "duration_s")) == 9
    assert toml_line(doc, ("scenes", "office", "objects", 1, "x")) == 14
    assert toml_line(doc, ("scenes", "office", "room", "width_m")) == 16
    assert toml_line(doc, ("display", "width_px")) is None


_KEYS = st.text(alphabet="abcdefghij_", min_size=1, max_size=6)


@given(st.dictionaries(_KEYS, st.dictionaries(_KEYS, st.integers(), min_size=1, max_size=4),
                       min_size=1, max_size=5))
def test_toml_line_finds_every_key_of_a_generated_document(tables):
    """Property: for any tables of keys, the line found holds that key, and tomllib agrees."""
    lines, where = [], {}
    for table, keys in tables.items():
        lines.append(f"[{table}]")
        for key, value in keys.items():
            lines.append(f"{key} = {value}")
            where[(table, key)] = len(lines)
    doc = "\n".join(lines) + "\n"
    parsed = tomllib.loads(doc)
    for (table, key), line in where.items():
        assert toml_line(doc, (table, key)) == line
        assert parsed[table][key] == tables[table][key]


def test_cli_check_prints_one_line_per_file_and_exits_2_on_a_problem(tmp_path):
    good = _impep("protocol", "check", "prerun-ambiguity", "free-viewing-vr", "impep-session-1")
    assert good.returncode == 0, good.stderr
    assert good.stdout.splitlines() == [
        "prerun-ambiguity: ok (psychophysics, task prerunambiguity, 8 trials)",
        "free-viewing-vr: ok (free-viewing-vr, task freeviewingvr, 4 rooms)",
        "impep-session-1: ok (active-perception, scenario session-1, 36 s)"]
    bad = tmp_path / "bad.toml"
    bad.write_text(resolve_protocol_path("exp1-aperture-coherence").read_text()
                   .replace("[timing]", "[timings]"))
    out = _impep("protocol", "check", str(bad), "exp2-aperture-coherence")
    assert out.returncode == 2
    assert out.stdout.splitlines() == ["exp2-aperture-coherence: ok (psychophysics, task "
                                       "exp2aperturecoherence, 64 trials)"]
    err = out.stderr.splitlines()
    assert len(err) == 1 and err[0].startswith(f"{bad}:") and "timings" in err[0], err
    assert "Traceback" not in out.stderr


def test_cli_schema_writes_one_schema_per_kind_and_refuses_a_file_as_out(tmp_path):
    out = _impep("protocol", "schema", "--out", str(tmp_path / "schemas"))
    assert out.returncode == 0, out.stderr
    written = sorted(p.name for p in (tmp_path / "schemas").iterdir())
    assert written == sorted(schema_file_name(k) for k in MODEL)
    (tmp_path / "file").write_text("x")
    refused = _impep("protocol", "schema", "--out", str(tmp_path / "file"))
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["prerun-ambiguity", "free-viewing-vr", "impep-session-1"])
def test_every_kind_shares_one_base_one_reader_and_one_error_format(tmp_path, name):
    """The same mistake reads the same in every kind: an unknown top-level field names the
    allowed ones; a TOML syntax error gives its line; a file that is not UTF-8 says so."""
    from impep.experiments.protocol import ProtocolModel

    kind = protocol_kind(name)
    assert issubclass(MODEL[kind], ProtocolModel)
    text = resolve_protocol_path(name).read_text()
    unknown = tmp_path / "unknown.toml"
    unknown.write_text(text.replace("\nname = ", "\nbogus_field = 1\nname = ", 1))
    with pytest.raises(ProtocolError) as info:
        load_any_protocol(unknown)
    allowed = ", ".join(MODEL[kind].model_fields)
    assert str(info.value) == f"{unknown}: bogus_field: unknown field (allowed: {allowed})"
    syntax = tmp_path / "syntax.toml"
    syntax.write_text(text + "\n[broken\n")
    with pytest.raises(ProtocolError, match=rf"^{syntax}: TOML syntax: .*at line "):
        load_any_protocol(syntax)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(text.encode() + "\n# caf\xe9\n".encode("latin-1"))
    with pytest.raises(ProtocolError, match=rf"^{latin}: not UTF-8 text"):
        load_any_protocol(latin)
