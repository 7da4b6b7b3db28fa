"""Viewing: the rerun logger and blueprint, the modal-basis recording, the PNG summaries."""
