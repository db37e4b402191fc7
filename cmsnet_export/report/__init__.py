"""What a person reads: report.md, report.html, the comparison of artefacts, and the terminal.

``format`` writes each kind of number once for all of them; ``console`` is what every command
prints; ``compare`` ranks artefacts; ``markdown``, ``html`` and ``plots`` write the files.
"""
