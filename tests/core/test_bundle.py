import json
import shutil

import numpy as np
import pytest

from efiln.bundle import MANIFEST, WEIGHTS, BundleError, find_bundles, load_bundle


def copy_of(bundle_path, tmp_path):
    dest = tmp_path / "efiln" / bundle_path.name
    shutil.copytree(bundle_path, dest)
    return dest


def test_round_trip_predicts_the_same(tiny_bundle, tmp_path):
    a = load_bundle(tiny_bundle)
    b = load_bundle(copy_of(tiny_bundle, tmp_path))
    fields = np.random.default_rng(0).normal(size=(10, 3)) * 1e6
    np.testing.assert_array_equal(a.predictor.predict(fields), b.predictor.predict(fields))
    assert a.manifest.name == "efiln" and a.manifest.version == 1
    assert a.manifest.normalization.features.min and a.manifest.training["preset"] == "paper"
    assert find_bundles(tmp_path) == [tmp_path / "efiln" / "1"]


def test_tampered_weights_are_refused(tiny_bundle, tmp_path):
    path = copy_of(tiny_bundle, tmp_path)
    data = bytearray((path / WEIGHTS).read_bytes())
    data[-5] ^= 0xFF
    (path / WEIGHTS).write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256 .* does not match"):
        load_bundle(path)


def test_truncated_weights_are_refused(tiny_bundle, tmp_path):
    path = copy_of(tiny_bundle, tmp_path)
    data = (path / WEIGHTS).read_bytes()
    (path / WEIGHTS).write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleError, match="truncated or tampered"):
        load_bundle(path)


def test_manifest_schema_faults_are_named(tiny_bundle, tmp_path):
    path = copy_of(tiny_bundle, tmp_path)
    manifest = json.loads((path / MANIFEST).read_text())
    del manifest["domain"]
    manifest["architecture"]["width"] = -3
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(BundleError) as err:
        load_bundle(path)
    assert "domain: Field required" in str(err.value)
    assert "architecture.width" in str(err.value)
    manifest = json.loads((tiny_bundle / MANIFEST).read_text())
    manifest["architecture"]["activation"] = "gelu"
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="unknown activation 'gelu'"):
        load_bundle(path)


def test_unparsable_or_missing_parts_are_named(tiny_bundle, tmp_path):
    path = copy_of(tiny_bundle, tmp_path)
    (path / MANIFEST).write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(path)
    shutil.copy(tiny_bundle / MANIFEST, path / MANIFEST)
    (path / WEIGHTS).unlink()
    with pytest.raises(BundleError, match="no weights.safetensors"):
        load_bundle(path)


def test_version_folder_must_match_manifest(tiny_bundle, tmp_path):
    dest = tmp_path / "efiln" / "7"
    shutil.copytree(tiny_bundle, dest)
    with pytest.raises(BundleError, match="folder says version 7"):
        load_bundle(dest)
