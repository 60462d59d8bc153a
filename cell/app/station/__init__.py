"""The operator station (`cell serve`): the cell's run loop in its own thread (`session`) behind a
FastAPI server (`server`): status, a stream of tick snapshots (`snapshots`), camera images with
perception's overlay (`overlays`), recorded runs (`replay`) and token-guarded control.
See docs/station.md."""
