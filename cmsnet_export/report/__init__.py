"""Reports a person reads: report.md, report.html, and the comparison of artefacts."""
