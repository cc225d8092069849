from sixd_cli.main import app

app()
