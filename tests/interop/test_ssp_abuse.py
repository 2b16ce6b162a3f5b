"""Abused SSP packages: one line and exit 2, nothing run, nothing read beyond the limits."""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

import pytest

from orchestrator.cli.main import main
from orchestrator.interop.ssp import SSD_NAME, read_ssp, write_ssp
from orchestrator.runs.scenario import Scenario

FMU = "resources/ImpedanceController.fmu"


@pytest.fixture(scope="module")
def package(tmp_path_factory, fmu_dir) -> Path:
    return write_ssp(Scenario(stop=0.05), fmu_dir, tmp_path_factory.mktemp("ssp") / "loop.ssp")


def rewrite(src: Path, dst: Path, ssd=None, extra: dict | None = None, rename: dict | None = None,
            fmu_members=None, fmu_extra: dict | None = None) -> Path:
    """A copy of the package: the SSD through ``ssd``, members renamed, extra members, and the
    controller FMU's own members through ``fmu_members`` (name -> new name)."""
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for name in zi.namelist():
            data = zi.read(name)
            if name == SSD_NAME and ssd is not None:
                data = ssd(data.decode()).encode()
            if name == FMU and (fmu_members is not None or fmu_extra):
                buf = io.BytesIO()
                with zipfile.ZipFile(io.BytesIO(data)) as fi, zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as fo:
                    for member in fi.namelist():
                        fo.writestr((fmu_members or str)(member), fi.read(member))
                    for member, blob in (fmu_extra or {}).items():
                        fo.writestr(member, blob)
                data = buf.getvalue()
            zo.writestr((rename or {}).get(name, name), data)
        for name, data in (extra or {}).items():
            zo.writestr(name, data)
    return dst


def refused(capsys, path: Path, tmp_path: Path, *words: str) -> str:
    out = tmp_path / "out"
    assert main(["run", "--ssp", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for w in words:
        assert w in err[0], err[0]
    assert not out.exists()
    return err[0]


def test_a_subnormal_base_step_is_refused_in_one_line(package, tmp_path, capsys):
    bad = rewrite(package, tmp_path / "bad.ssp", ssd=lambda t: t.replace('baseStepSize="0.001"',
                                                                         'baseStepSize="1e-320"'))
    refused(capsys, bad, tmp_path, "1e-320", "communication steps")


def test_a_malformed_ssv_is_refused_in_one_line(package, tmp_path, capsys):
    # the controller's parameters from a parameter file, and that file broken
    text = zipfile.ZipFile(package).read(SSD_NAME).decode()
    i = text.index('name="controller"')
    j = text.index("<ssd:ParameterBinding>", i)
    k = text.index("</ssd:ParameterBinding>", j) + len("</ssd:ParameterBinding>")
    new = text[:j] + '<ssd:ParameterBinding source="resources/bad.ssv"/>' + text[k:]
    bad = rewrite(package, tmp_path / "bad.ssp", ssd=lambda t: new,
                  extra={"resources/bad.ssv": "<ssv:ParameterSet xmlns:ssv='x'><unclosed>"})
    refused(capsys, bad, tmp_path, "bad.ssv", "not well-formed XML")


@pytest.mark.parametrize("name", ["/abs/ArmWall.so", "binaries\\linux64\\x.so"])
def test_an_fmu_with_an_absolute_or_backslash_entry_name_is_refused(package, tmp_path, capsys, name):
    bad = rewrite(package, tmp_path / "bad.ssp",
                  fmu_members=lambda m: name if m.startswith("binaries/linux64/") and m.endswith("Controller.so") else m)
    refused(capsys, bad, tmp_path, "unsafe entry name", repr(name))


def test_a_package_member_with_a_backslash_name_is_refused(package, tmp_path, capsys):
    bad = rewrite(package, tmp_path / "bad.ssp", rename={FMU: FMU.replace("/", "\\")},
                  ssd=lambda t: t.replace(f'source="{FMU}"', f'source="{FMU.replace("/", chr(92))}"'))
    refused(capsys, bad, tmp_path, "unsafe entry name")


def test_duplicate_component_names_are_refused(package, tmp_path, capsys):
    bad = rewrite(package, tmp_path / "bad.ssp", ssd=lambda t: t.replace('name="controller"', 'name="plant"', 1))
    refused(capsys, bad, tmp_path, "two components are named 'plant'")


def test_members_and_fmus_above_the_size_limit_are_refused_before_they_are_read(package, tmp_path, capsys,
                                                                               monkeypatch):
    monkeypatch.setenv("RPIC_MAX_ARCHIVE_BYTES", "100000")  # below one FMU: as a 2 GiB member would be
    line = refused(capsys, package, tmp_path, "above the limit of 100000 bytes", "RPIC_MAX_ARCHIVE_BYTES")
    assert ".fmu" in line
    monkeypatch.setenv("RPIC_MAX_ARCHIVE_BYTES", "4000000")  # the member fits, the FMU unpacked does not
    bomb = rewrite(package, tmp_path / "bomb.ssp", fmu_extra={"resources/zeros": bytes(8_000_000)})
    assert zipfile.ZipFile(bomb).getinfo(FMU).file_size < 4_000_000
    refused(capsys, bomb, tmp_path, "unpacked", "above the limit")
    monkeypatch.delenv("RPIC_MAX_ARCHIVE_BYTES")
    assert read_ssp(package).components  # the default limit is far above a real package


def test_an_explicit_case_replaces_the_packages_mode(package):
    s = read_ssp(package).scenario(case="rpic")
    assert s.case == "rpic" and s.parameters()["controller"]["mode"] == 2


def test_a_package_without_our_annotation_gets_the_case_of_its_mode(package, tmp_path):
    bad = rewrite(package, tmp_path / "plain.ssp", ssd=lambda t: t.replace('case="pic_exact"', 'case=""').replace(
        '<ssv:Integer value="1" />', '<ssv:Integer value="0" />', 1))
    s = read_ssp(bad).scenario()
    assert s.case == "ic" and s.parameters()["controller"]["mode"] == 0


def test_an_interrupted_export_says_whether_the_package_was_written(fmu_dir, tmp_path, capsys, monkeypatch):
    """The line was a bare 'interrupted' (an outside signal battery): the package is renamed in
    whole, so the command says what the folder shows."""
    from orchestrator.interop import ssp

    real = ssp.write_ssp
    out = tmp_path / "x.ssp"

    def export(after: bool) -> str:
        def cut(*a, **k):
            if after:
                real(*a, **k)
            raise KeyboardInterrupt

        monkeypatch.setattr(ssp, "write_ssp", cut)
        assert main(["export-ssp", "--fmu-dir", str(fmu_dir), "--out", str(out)]) == 130
        return capsys.readouterr().err.strip().splitlines()[-1].removeprefix("rpic: interrupted (SIGINT): ")

    assert export(after=False) == f"'{out}' not written" and not out.exists()
    assert export(after=True) == f"'{out}' written" and zipfile.is_zipfile(out)
    assert export(after=False) == f"'{out}' not written, the file there as it was"
