"""convert_files with a pool: this process converts from the back while the spawned worker takes the front."""
from __future__ import annotations

from pathlib import Path

from _mocap_fixtures import make_trial
from agbr_rerun.convert import convert_files
from agbr_rerun.readers import write_qualisys_3d


def test_pool_and_parent_convert_every_file_once_with_progress(tmp_path):
    src = tmp_path / "trials"
    for i in range(9):
        write_qualisys_3d(make_trial(n_frames=40, seed=i, bodies=False), src / f"t{i}.tsv")
    good = (src / "t0.tsv").read_bytes()
    (src / "t4.tsv").write_bytes(good[: len(good) // 2])  # cut short: fails, the batch goes on
    calls = []
    two = convert_files([src], tmp_path / "w2", workers=2, progress=lambda d, n, r: calls.append((d, n, r)))
    one = convert_files([src], tmp_path / "w1", workers=1)
    assert [c[0] for c in calls] == list(range(10)) and {c[1] for c in calls} == {9}
    assert sorted(Path(c[2].source).name for c in calls[1:]) == sorted(f"t{i}.tsv" for i in range(9))
    def names(rep):
        return [(r.status, Path(r.source).name) for r in rep.results]

    assert names(two) == names(one)
    assert [Path(r.source).name for r in two.failed] == ["t4.tsv"]
    for r in one.converted:
        rel = Path(r.output).relative_to(tmp_path / "w1")
        assert (tmp_path / "w2" / rel).read_bytes() == Path(r.output).read_bytes()
