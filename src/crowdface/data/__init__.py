"""Data shipped with crowdface: the measurement set, the default landmark file, the population tables."""

from pathlib import Path

DATA_DIR = Path(__file__).parent
MEASUREMENT_FILE = DATA_DIR / "measurements.json"
DEFAULT_LANDMARK_FILE = DATA_DIR / "makehuman_landmarks.json"
POPULATION_DIR = DATA_DIR / "populations"
