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


def head_section(bundle, levels=(0.04, 0.11)):
    from efiln.bundle import AmortizedModel, AmortizedNormalizationModel, ArchitectureModel, ScaleModel

    norm = bundle.manifest.normalization
    return AmortizedModel(
        noise_levels=levels,
        architecture=ArchitectureModel(**bundle.manifest.architecture.model_dump()),
        normalization=AmortizedNormalizationModel(
            features=norm.features,
            noise=ScaleModel(min=[np.log10(levels[0])], max=[np.log10(levels[1])], symmetric=True),
            positions=norm.positions,
        ),
        training={"steps_run": 1},
    )


def head_tensors(bundle, rng):
    """Random tensors of the head's shapes: the bundle's network with one more input column."""
    from efiln.network import layer_names

    arch = bundle.predictor.arch
    sizes = [arch.inputs + 1] + [arch.width] * (arch.hidden_layers + 1) + [3]
    tensors = {}
    for (w, b), fan_in, fan_out in zip(layer_names(arch), sizes, sizes[1:], strict=False):
        tensors[w] = rng.uniform(-0.3, 0.3, (fan_out, fan_in)).astype(np.float32)
        tensors[b] = rng.uniform(-0.1, 0.1, fan_out).astype(np.float32)
    return tensors


def save_with_head(base_path, root, section=None, tensors=None):
    from safetensors.numpy import load_file

    from efiln.bundle import save_bundle

    base = load_bundle(base_path)
    head = head_tensors(base, np.random.default_rng(5)) if tensors is None else tensors
    return save_bundle(
        root,
        base.name,
        load_file(base_path / WEIGHTS),
        base.predictor.arch,
        base.predictor.feature_scale,
        base.predictor.position_scale,
        base.layout,
        base.domain,
        training=base.manifest.training,
        amortized=head_section(base) if section is None else section,
        amortized_tensors=head,
    ), head


def test_a_bundle_without_a_head_has_no_amortized_key(tiny_bundle):
    assert "amortized" not in json.loads((tiny_bundle / MANIFEST).read_text())
    assert load_bundle(tiny_bundle).amortized is None


def test_an_amortized_head_round_trips_beside_the_same_network(tiny_bundle, tmp_path):
    from efiln.network import AMORTIZED_PREFIX

    path, head = save_with_head(tiny_bundle, tmp_path)
    base, bundle = load_bundle(tiny_bundle), load_bundle(path)
    fields = np.random.default_rng(0).normal(size=(10, 3)) * 1e6
    np.testing.assert_array_equal(bundle.predictor.predict(fields), base.predictor.predict(fields))
    assert bundle.amortized is not None and bundle.amortized.noise_levels == (0.04, 0.11)
    assert bundle.amortized.covers(0.05) and not bundle.amortized.covers(0.2)
    manifest = json.loads((path / MANIFEST).read_text())["amortized"]
    assert manifest["noise_levels"] == [0.04, 0.11] and manifest["loss"] == "l1"
    assert manifest["estimate"] == "posterior-median" and manifest["std"] == "cramer-rao"
    from safetensors.numpy import load_file

    stored = load_file(path / WEIGHTS)
    assert {k for k in stored if k.startswith(AMORTIZED_PREFIX)} == {AMORTIZED_PREFIX + k for k in head}
    out = bundle.amortized.predict(fields, 0.05)
    assert out.shape == (10, 3) and np.isfinite(out).all()


def test_head_tensors_that_do_not_fit_are_refused(tiny_bundle, tmp_path):
    base = load_bundle(tiny_bundle)
    wrong = head_tensors(base, np.random.default_rng(1))
    wrong["layers.0.weight"] = wrong["layers.0.weight"][:, :-1]  # no noise column
    with pytest.raises(ValueError, match="amortized head's tensors do not fit"):
        save_with_head(tiny_bundle, tmp_path, tensors=wrong)
    # Written by hand: head tensors in the weights but no manifest section.
    path, _ = save_with_head(tiny_bundle, tmp_path)
    manifest = json.loads((path / MANIFEST).read_text())
    del manifest["amortized"]
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="unexpected .*amortized.layers.0.weight"):
        load_bundle(path)


def test_a_head_section_naming_bad_levels_is_refused(tiny_bundle, tmp_path):
    path, _ = save_with_head(tiny_bundle, tmp_path)
    manifest = json.loads((path / MANIFEST).read_text())
    for levels, message in (([0.0, 0.1], "start above 0"), ([0.1, 0.05], "lo <= hi")):
        manifest["amortized"]["noise_levels"] = levels
        (path / MANIFEST).write_text(json.dumps(manifest))
        with pytest.raises(BundleError, match=message):
            load_bundle(path)
    manifest["amortized"]["noise_levels"] = [0.04, 0.11]
    manifest["amortized"]["loss"] = "mse"
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="amortized.loss"):
        load_bundle(path)


def calibration_section():
    from efiln.calibration import CalibrationModel

    return CalibrationModel(
        based_on=1,
        survey_sha256="ab" * 32,
        survey_readings=60,
        fit=["currents", "gains"],
        parameters=[{"name": "current[0]", "planned": 1.0, "fitted": 1.06, "std": 0.01}],
        chi2_before=3510.0,
        chi2_after=171.5,
        dof=172.4,
        unseparated=[{"kind": "correlated", "parameters": ["current[0]", "gain[x]"], "correlation": -0.99}],
        created="2026-12-21T18:00:00Z",
    )


def test_a_calibration_section_round_trips_and_is_absent_without_one(tiny_bundle, tmp_path):
    from safetensors.numpy import load_file

    from efiln.bundle import save_bundle

    assert "calibration" not in json.loads((tiny_bundle / MANIFEST).read_text())
    assert load_bundle(tiny_bundle).manifest.calibration is None
    base = load_bundle(tiny_bundle)
    args = (load_file(tiny_bundle / WEIGHTS), base.predictor.arch, base.predictor.feature_scale)
    rest = (base.predictor.position_scale, base.layout, base.domain, base.manifest.training)
    path = save_bundle(tmp_path, base.name, *args, *rest, calibration=calibration_section())
    written = load_bundle(path)
    assert written.manifest.calibration == calibration_section()
    assert written.manifest.sha256 == base.manifest.sha256
    section = json.loads((path / MANIFEST).read_text())["calibration"]
    assert section["based_on"] == 1 and section["parameters"][0]["fitted"] == 1.06
    assert "amortized" not in json.loads((path / MANIFEST).read_text())
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["calibration"]["survey_sha256"] = "not a digest"
    del manifest["calibration"]["dof"]
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(BundleError) as err:
        load_bundle(path)
    assert "calibration.survey_sha256" in str(err.value) and "calibration.dof: Field required" in str(err.value)
