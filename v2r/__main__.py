from .cli import app

app(prog_name="v2r")
