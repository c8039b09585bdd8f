"""`drnwm serve`: an interactive page that drives the world models (docs/serve.md).

`drnwm.serve.session` holds the world models and one user's drive (no web code);
`drnwm.serve.app` builds the Gradio page from plain callbacks and launches it.
"""
