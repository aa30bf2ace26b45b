"""The phase-diagram store at its edges: two processes on one folder, unreadable chunks
and manifests, inputs that name the same settings differently."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import jaxyield as jy
from jaxyield import cli
from jaxyield.sweep import FORMAT, StoreWarning, SweepStore

# the sizes of test_phase_diagram (one compiled kernel for both files' small sweeps)
EPM = dict(streamlines=4, elements=500, strain_max=2.0)
CLI = ["phase-diagram", "epm", "--gdot", "1e-2", "--ltilde", "0.1,0.3", "--seeds", "1",
       "--streamlines", "4", "--elements", "500", "--strain-max", "2", "--quiet"]


def _sweep(store, **kw):
    return jy.phase_diagram("epm", [1e-2], ltilde=[0.1, 0.3], seeds=1, progress=False, store=store,
                            **dict(EPM, **kw))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "s"
    return path, _sweep(path)


_RACE = textwrap.dedent("""
    import sys, time
    from jaxyield.sweep import SweepStore
    eta, start, dirs = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3:]
    for i, d in enumerate(dirs):
        while time.time() < start + 0.1 * i:
            pass
        try:
            st = SweepStore(d, dict(format="test", eta=eta))
            st.save("banded", dict(key=["k"], gdot=[1.0], annealing=[1.0], seed=[0], status=[0], eta=[eta]))
            print("created" if st.manifest["settings"]["eta"] == eta else "wrong")
        except ValueError as e:
            print("refused" if "other settings" in str(e) else "error: " + str(e))
""")


@pytest.mark.parametrize("etas, n, expect", [((0.05, 0.08), 40, ["created", "refused"]),
                                             ((0.05, 0.05), 8, ["created", "created"])])
def test_two_processes_starting_at_once_never_mix_settings(tmp_path, etas, n, expect):
    """Two processes open the same new folders at the same instants.  With different
    settings, in every folder exactly one creates the store and the other is refused, and
    the chunks there are the creator's only; with the same settings both use it."""
    dirs = [str(tmp_path / f"d{i}") for i in range(n)]
    start = time.time() + 4.0  # both processes imported and spinning by then
    procs = [subprocess.Popen([sys.executable, "-c", _RACE, str(eta), str(start), *dirs], text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for eta in etas]
    outs = [p.communicate(timeout=120) for p in procs]
    lines = [o[0].split() for o in outs]
    assert all(len(l) == len(dirs) for l in lines), outs
    for i, d in enumerate(dirs):
        got = sorted(l[i] for l in lines)
        assert got == expect, (d, got)
        st = SweepStore.open(d)
        eta = st.manifest["settings"]["eta"]
        rec = st.records("banded")
        assert rec["eta"].tolist() == [eta]  # no chunk of the other settings is read


def test_cli_refuses_a_second_run_with_other_settings(store, tmp_path, capsys):
    path, _ = store
    rc = cli.main(CLI + ["--w", "0.1", "--out", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "w: stored 0.05, now 0.1" in err[0], err


def test_chunks_of_other_settings_are_never_read(store, tmp_path):
    path, ref = store
    work = _copy(path, tmp_path / "copy")
    other = tmp_path / "other"
    _sweep(other, w=0.1)
    mine = SweepStore.open(work)
    for f in os.listdir(other / "chunks"):  # chunks copied in from another run's store
        shutil.copy(other / "chunks" / f, work / "chunks" / f)
    # and one renamed to look like this store's: its tag inside still says whose it is
    renamed = sorted(f for f in os.listdir(other / "chunks") if f.startswith("banded-"))[0]
    shutil.copy(other / "chunks" / renamed, work / "chunks" / f"banded-{mine.tag}-{'0' * 20}.npz")
    with pytest.warns(StoreWarning, match="made with other settings"):
        back = jy.load(work)
    assert back.attrs["w"] == 0.05
    np.testing.assert_array_equal(back.S_max.sel(ltilde=ref.ltilde.values).values, ref.S_max.values)


def _copy(src, dest):
    shutil.copytree(src, dest)
    return dest


def test_truncated_chunk_is_named_skipped_and_recomputed(store, tmp_path, capsys):
    path, ref = store
    work = _copy(path, tmp_path / "copy")
    chunk = sorted(f for f in os.listdir(work / "chunks") if f.startswith("banded-"))[0]
    with open(work / "chunks" / chunk, "r+b") as fh:
        fh.truncate(os.path.getsize(work / "chunks" / chunk) // 2)
    with pytest.warns(StoreWarning, match=f"unreadable chunk .*{chunk}"):
        partial = jy.load(work)
    assert int((partial.status == -1).sum()) == 1  # that chunk's member is "not run"
    # the CLI's plot says so in one line and still draws
    rc = cli.main(["plot", str(work), "--out", str(tmp_path / "p.png")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0 and len(err) == 1 and chunk in err[0] and err[0].startswith("jaxyield: warning:"), err
    # a resume computes that member again and sets the unreadable file aside
    with pytest.warns(StoreWarning, match="computed again"):
        again = _sweep(work)
    assert again.attrs["n_computed"] == 1 and again.attrs["n_reused"] == 1
    assert os.listdir(work / "chunks" / "unreadable") == [chunk]
    np.testing.assert_array_equal(again.S_max.values, ref.S_max.values)


@pytest.mark.parametrize("text", [b"", b"{not json", b"\xff\xfe", b"[1, 2]", b'{"settings": 3}'])
def test_unreadable_manifest_names_the_file(tmp_path, capsys, text):
    path = tmp_path / "bad"
    os.makedirs(path / "chunks")
    (path / "manifest.json").write_bytes(text)
    with pytest.raises(ValueError, match="manifest.json"):
        jy.load(path)
    rc = cli.main(["plot", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "manifest.json" in err[0], err


def test_single_precision_coordinates_name_the_same_points(store):
    path, _ = store
    again = jy.phase_diagram("epm", np.float32([1e-2]), ltilde=np.float32([0.1, 0.3]), seeds=1,
                             progress=False, store=path, **EPM)
    assert again.attrs["n_computed"] == 0 and again.sizes["gdot"] == 1 and again.sizes["ltilde"] == 2
    assert again.gdot.values.tolist() == [0.01] and sorted(again.ltilde.values.tolist()) == [0.1, 0.3]
    assert jy.load(path).sizes["ltilde"] == 2


def test_an_option_given_at_its_default_is_the_same_setting(store, capsys):
    path, ref = store
    rc = cli.main(CLI + ["--h-max", "10", "--predict", "0.3", "--out", str(path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["n_computed"] == 0 and out["n_reused"] == 2
    with pytest.raises(ValueError, match="h_max: stored '<missing>', now 5.0"):
        _sweep(path, h_max=5.0)


def test_store_format_and_tag_in_the_manifest(store):
    path, _ = store
    st = SweepStore.open(path)
    assert st.manifest["settings"]["format"] == FORMAT
    names = os.listdir(path / "chunks")
    assert names and all(f.split("-")[1] == st.tag for f in names if f.endswith(".npz"))
