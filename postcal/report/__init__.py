"""Results, the human report, figures and the HTML page, rendered from typed records."""
