from mcps.cli import app  # placeholder until the simulation commands land
