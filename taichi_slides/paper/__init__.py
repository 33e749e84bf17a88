"""The reproduction of Tadić's paper: every figure, a results table beside the paper's
numbers, the study of the disagreements and the error against run time.

    python scripts/reproduce.py [--quick | --full | --smoke] ...   (or python -m taichi_slides.paper)

Modules, in the order a campaign uses them:

numbers      the paper's numbers and the exact mu0 = 1 values, as data
campaign     the plan (which runs each part needs, at which sizes), running it
             through the sweep runner, and the command line
variants     other readings of the rules, for the disagreement study (Taichi)
experiments  the numbers behind every figure and row, all from `taichi_slides.analysis`
draw         the figures (matplotlib; the only module here that draws)
results      the results table and its verdicts: MEDIA/results.md and results.json
study        the disagreement study under the table

Nothing is imported here, so that `import taichi_slides.paper.draw` (or any module
but `variants`) loads no Taichi.
"""
