"""Tests import the project's flat modules (metavla, anp, data, ...) from the repository root."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
