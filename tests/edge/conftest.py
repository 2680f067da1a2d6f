import sys
from pathlib import Path

# the edge tests share edge_synth.py (ray-cast scenes, tiny real bundles)
sys.path.insert(0, str(Path(__file__).parent))
