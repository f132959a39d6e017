"""One name per stage: the subcommand of a dvc.yaml stage is the stage's name (hyphens for
underscores); another name of a stage, and the options' other spellings, run as the name to
write with one notice line; no command has two options whose names differ by a few letters."""

from __future__ import annotations

import argparse
import difflib
import itertools
from pathlib import Path

import pytest
import yaml
from lapcam.pipeline.cli import OTHER_NAMES, STAGES, build_parser, main

ROOT = Path(__file__).resolve().parents[2]


def test_every_dvc_stage_runs_the_subcommand_of_its_name():
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    subcommands = {name for name, _, _ in STAGES}
    for name, stage in stages.items():
        words = stage["cmd"].split()
        assert words[:2] == ["lapcam", name.replace("_", "-")], (name, stage["cmd"])
        assert words[1] in subcommands
    assert not set(OTHER_NAMES) & subcommands


@pytest.mark.parametrize("old,new", sorted(OTHER_NAMES.items()))
def test_another_name_of_a_stage_runs_it_with_one_notice(tmp_path, capsys, old, new):
    """The stage's own checks run (an --out that is a file), under the stage's name."""
    out = tmp_path / "a_file"
    out.write_text("")
    argv = [old, "--out", str(out)] + (["--cohort", "2"] if new == "estimation" else [])
    assert main(argv) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines[0] == (f"lapcam: notice: 'lapcam {old}' is read as 'lapcam {new}' (the name "
                        f"of the stage); write that")
    assert len(lines) == 2 and lines[1].startswith(f"lapcam {new}: error: "), lines


@pytest.mark.parametrize("stage", ["fmus", "fe", "design"])
def test_parameters_is_read_as_fit_table_with_one_notice(capsys, stage):
    args = build_parser(stage).parse_args([stage, "--out", "o", "--parameters", "fit.csv"])
    assert args.fit_table == Path("fit.csv") and args.params == Path("params.yaml")
    assert capsys.readouterr().err == (f"lapcam {stage}: notice: --parameters is read as "
                                       f"--fit-table; write that\n")
    args = build_parser(stage).parse_args([stage, "--out", "o", "--fit-table", "fit.csv",
                                           "--params", "p.yaml"])
    assert (args.fit_table, args.params) == (Path("fit.csv"), Path("p.yaml"))
    assert capsys.readouterr().err == ""


def test_patients_is_read_as_patient_and_a_folder_is_a_cohort_of_files(tmp_path, capsys):
    parser = build_parser("estimation")
    args = parser.parse_args(["estimation", "--out", "o", "--patients", str(tmp_path)])
    assert args.patient == tmp_path
    assert "--patients is read as --patient; write that" in capsys.readouterr().err
    with pytest.raises(SystemExit):      # still one of --patient and --cohort
        parser.parse_args(["estimation", "--out", "o", "--patients", "x", "--cohort", "2"])


def _long_options(parser: argparse.ArgumentParser) -> list[str]:
    return sorted({o for a in parser._actions if a.help != argparse.SUPPRESS
                   for o in a.option_strings if o.startswith("--")})


def test_no_command_has_two_options_that_differ_by_a_few_letters():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    close = [(name, a, b) for name, stage in sub.choices.items()
             for a, b in itertools.combinations(_long_options(stage), 2)
             if difflib.SequenceMatcher(None, a, b).ratio() >= 0.7]
    assert close == []
    # the measure sees the pair it is meant to see
    assert difflib.SequenceMatcher(None, "--params", "--parameters").ratio() >= 0.7
    assert difflib.SequenceMatcher(None, "--patient", "--patients").ratio() >= 0.7
