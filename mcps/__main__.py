from mcps.app.cli import app

app(prog_name="mcps")
