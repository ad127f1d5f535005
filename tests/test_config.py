"""The configuration is the lowest layer: it imports nothing else from the package."""

import subprocess
import sys


def test_config_imports_no_other_textinplace_module(tmp_path):
    """Not on import, nor when the fingerprint hashes a checkpoint and text-branch weights."""
    (tmp_path / "weights.pt").write_bytes(b"weights")
    probe = (
        "import sys; from textinplace.config import ModelConfig; w = sys.argv[1]; "
        "ModelConfig(checkpoint=w, text_branch='adapter', text_weights=w).fingerprint(); "
        "print(sorted(m for m in sys.modules if m.startswith('textinplace')))"
    )
    run = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "weights.pt")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "['textinplace', 'textinplace.config']"


def test_checkpoint_file_names_the_shipped_weights(tmp_path):
    import pytest

    from textinplace.config import WEIGHTS_DIR, checkpoint_file

    shipped = sorted(WEIGHTS_DIR.glob("*.pt"))
    if shipped:
        assert checkpoint_file(shipped[0].stem) == shipped[0]
    (tmp_path / "mine.pt").write_bytes(b"x")
    assert checkpoint_file(str(tmp_path / "mine.pt")) == tmp_path / "mine.pt"
    with pytest.raises(FileNotFoundError, match="no such checkpoint file"):
        checkpoint_file(str(tmp_path / "absent.pt"))


def test_maps_made_before_the_detector_settings_keep_their_fingerprint_and_settings():
    import hashlib
    import json
    from dataclasses import asdict, replace

    from textinplace.config import BEFORE_READING_SETTINGS, ModelConfig

    legacy = replace(ModelConfig(), **BEFORE_READING_SETTINGS)
    saved = {k: v for k, v in asdict(legacy).items() if k not in BEFORE_READING_SETTINGS}  # as an old map stored it
    payload = {k: v for k, v in saved.items() if k not in ("text_branch", "text_weights")}
    assert legacy.fingerprint() == hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
    assert ModelConfig.from_dict(saved) == legacy
    for changed in (replace(legacy, det_dilation=False), replace(legacy, det_runtime="openvino")):
        assert changed.fingerprint() != legacy.fingerprint()
        assert ModelConfig.from_dict(asdict(changed)) == changed
