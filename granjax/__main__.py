from granjax._cli import entry


entry()
