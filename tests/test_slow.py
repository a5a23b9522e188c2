"""Full-scale study (marked slow: `make test-all` or `pytest -m slow`, about 90 s on 2 cores)."""
import json

import pytest

from ergodic_sddp.cli import main


@pytest.mark.slow
def test_full_default_study_reproduces_the_high_noise_claims(tmp_path):
    out = tmp_path / "full"
    assert main(["reproduce", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["cells"]) == 16 and all(c["rollouts"] == 1000 for c in summary["cells"])
    claims = {c["claim"]: c["holds"] for c in summary["claims"]}
    high = [name for name in claims if "sigma >= 0.4" in name]
    assert len(high) == 4 and all(claims[name] for name in high)
    assert claims["the S-DDP speed (mean abs V over the horizon) shrinks as sigma grows (Fig. 6)"]
    assert all(c["nominal"]["converged"] for c in summary["cells"])
