from tokensteer.cli import app

app(prog_name="tokensteer")
