"""Where the shared real CSI captures are: `../shared` beside the checkout (CI's layout), else /work/shared."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = next((p for p in (ROOT.parent / "shared", Path("/work/shared")) if p.exists()), ROOT.parent / "shared")
CSI_FIXTURES = SHARED / "fixtures" / "csi"
