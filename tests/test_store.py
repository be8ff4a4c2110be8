"""Persistence: one .npz without pickle, JSON header, version and content hash."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from agbr_rerun import __version__
from agbr_rerun.errors import ModelError
from agbr_rerun.models import (
    AGBR,
    GBR,
    GeometricModel,
    PhaseModel,
    load_objects,
    read_header,
    register_persistable,
    save_objects,
    store,
)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    t = np.arange(3000) / 100.0
    phase = np.mod(2 * np.pi * 1.1 * t, 2 * np.pi)
    r = np.c_[np.cos(phase), np.sin(phase)] * (1 + 0.1 * rng.standard_normal((3000, 1)))
    X = np.hstack([r, np.gradient(r, 0.01, axis=0)]) + 0.01 * rng.standard_normal((3000, 4))
    y = np.c_[X[:, 2] + 0.3 * X[:, 0], X[:, 3], 0.5 * X[:, 2] * X[:, 1]] + 0.02 * rng.standard_normal((3000, 3))
    return X, y, phase


@pytest.fixture(scope="module")
def models(data):
    X, y, ph = data
    return {
        "gbr": GBR(n_components=8, guard=None).fit(X, y),
        "agbr": AGBR(n_components=8, evidence="previous").fit(X, y),
        "phase": PhaseModel(n_harmonics=3).fit(X, y, phase=ph),
        "geometric": GeometricModel(n_bins=12, n_harmonics=3).fit(X, y, phase=ph),
    }


def predictions(models, X, y, ph):
    yp = np.vstack([y[:1], y[:-1]])
    out = {}
    for name, m in models.items():
        kw = {"X_prev": np.vstack([X[:1], X[:-1]])} if getattr(m, "evidence", None) == "previous" else {}
        out[name] = m.predict(X, y_prev=yp, phase=ph, **kw)
        out[name + "_rollout"] = m.rollout(X[:600].reshape(6, 100, 4), y[:600:100], phase=ph[:600].reshape(6, 100))
    return out


def test_save_load_gives_identical_predictions(tmp_path, data, models):
    X, y, ph = data
    path = save_objects(tmp_path / "m.npz", models, meta={"experiment": "unit"})
    loaded = load_objects(path)
    assert set(loaded) == set(models)
    before, after = predictions(models, X, y, ph), predictions(loaded, X, y, ph)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])
    assert loaded["agbr"].n_augmented_ == models["agbr"].n_augmented_ > 0
    assert loaded["gbr"].get_params() == models["gbr"].get_params()
    header = read_header(path)
    assert header["version"] == __version__ and header["meta"] == {"experiment": "unit"}
    assert header["objects"]["agbr"]["class"] == "AGBR"
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write leaves no temporary behind
    # the file holds plain arrays only: numpy can read every member without pickle
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)


def test_single_model_save_and_load(tmp_path, data, models):
    X, _, ph = data
    models["geometric"].save(tmp_path / "geo.npz")
    g = GeometricModel.load(tmp_path / "geo.npz")
    np.testing.assert_array_equal(g.predict(X, phase=ph), models["geometric"].predict(X, phase=ph))
    with pytest.raises(ModelError, match="no GBR"):
        GBR.load(tmp_path / "geo.npz")


def rewrite(path, out, edit_header=None, edit_arrays=None):
    """Write a modified copy of a saved file, recomputing the hash only when asked (edit_header)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays.pop("__agbr__").tobytes().decode())
    if edit_arrays:
        edit_arrays(arrays)
    if edit_header:
        header.pop("sha256")
        edit_header(header)
        header["sha256"] = store._digest(arrays, header)
    arrays["__agbr__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(out, **arrays)
    return out


def test_other_version_tampering_and_unknown_class_are_refused(tmp_path, models):
    path = save_objects(tmp_path / "m.npz", {"gbr": models["gbr"]})

    def version(h):
        h["version"] = "0.0.1"

    with pytest.raises(ModelError, match="written by agbr-rerun 0.0.1"):
        load_objects(rewrite(path, tmp_path / "v.npz", edit_header=version))

    def tamper(a):
        a["gbr/means"] = a["gbr/means"].copy()
        a["gbr/means"][0, 0] += 1e-9

    with pytest.raises(ModelError, match="hash mismatch"):
        load_objects(rewrite(path, tmp_path / "t.npz", edit_arrays=tamper))

    def params(h):  # metadata edits are covered by the hash too
        h["objects"]["gbr"]["meta"]["params"]["gamma"] = 0.5

    tampered = rewrite(path, tmp_path / "p.npz")
    with np.load(tampered, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    text = arrays["__agbr__"].tobytes().decode().replace('"gamma": 1.0', '"gamma": 0.5')
    arrays["__agbr__"] = np.frombuffer(text.encode(), dtype=np.uint8)
    np.savez(tampered, **arrays)
    with pytest.raises(ModelError, match="hash mismatch"):
        load_objects(tampered)

    def unknown(h):
        h["objects"]["gbr"]["class"] = "os.system"

    with pytest.raises(ModelError, match="unknown class"):
        load_objects(rewrite(path, tmp_path / "u.npz", edit_header=unknown))

    # with the hash recomputed (rewrite does): a header of the wrong shape, and a parameter the model refuses
    def not_an_object(h):
        h["objects"]["gbr"] = "x"

    with pytest.raises(ModelError, match=r"o.npz: corrupt model header \(object 'gbr' is not"):
        load_objects(rewrite(path, tmp_path / "o.npz", edit_header=not_an_object))

    def text_parameter(h):
        h["objects"]["gbr"]["meta"]["params"]["n_components"] = "3"

    with pytest.raises(ModelError, match=r"k.npz: cannot rebuild 'gbr' \(GBR\): .*n_components"):
        load_objects(rewrite(path, tmp_path / "k.npz", edit_header=text_parameter))


def test_non_model_files_are_refused(tmp_path):
    (tmp_path / "text.npz").write_text("hello")
    np.save(tmp_path / "bare.npy", np.arange(3))
    np.savez(tmp_path / "plain.npz", a=np.arange(3))
    np.savez(tmp_path / "objects.npz", a=np.array([{"x": 1}], dtype=object))
    with zipfile.ZipFile(tmp_path / "broken.npz", "w") as zf:
        zf.writestr("__agbr__.npy", b"not an array")
    (tmp_path / "table.csv").write_text("name,age\nbob,3\n")
    for name, msg in [
        ("text.npz", "not an .npz archive"),
        ("table.csv", "not an .npz archive"),
        ("bare.npy", "bare .npy"),
        ("plain.npz", "no __agbr__"),
        ("objects.npz", "no __agbr__|not a valid"),
        ("broken.npz", "corrupt model header|not a valid"),
        ("missing.npz", "not a readable"),
    ]:
        with pytest.raises(ModelError, match=msg) as err:
            load_objects(tmp_path / name)
        assert "pickle" not in str(err.value)  # never advise unpickling a file we refused


def test_registry_accepts_external_classes_and_refuses_unregistered(tmp_path):
    class Unregistered:
        def get_state(self):
            return {}, {}

    with pytest.raises(ModelError, match="not a registered"):
        save_objects(tmp_path / "x.npz", {"thing": Unregistered()})

    @register_persistable
    class Basis:
        def __init__(self, components):
            self.components = components

        def get_state(self):
            return {"components": self.components}, {"kind": "pca"}

        @classmethod
        def from_state(cls, arrays, meta):
            assert meta == {"kind": "pca"}
            return cls(arrays["components"])

    basis = Basis(np.eye(3)[:2])
    got = load_objects(save_objects(tmp_path / "b.npz", {"basis": basis}))["basis"]
    np.testing.assert_array_equal(got.components, basis.components)
    with pytest.raises(ModelError, match="invalid object name"):
        save_objects(tmp_path / "y.npz", {"a/b": basis})
    with pytest.raises(TypeError):
        register_persistable(Unregistered)


def test_unfitted_model_cannot_be_saved(tmp_path):
    with pytest.raises(ModelError, match="not fitted"):
        save_objects(tmp_path / "z.npz", {"m": GBR()})
    assert not (tmp_path / "z.npz").exists()
