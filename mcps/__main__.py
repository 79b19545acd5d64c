from mcps.cli import app

app(prog_name="mcps")
