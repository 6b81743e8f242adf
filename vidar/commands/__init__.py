"""One module per CLI command; each takes the composed config and the run folder."""
