"""The depth-supervision study (docs/study.md) as a package, one module per role, imports flowing one way
(spec, records -> selection -> scenes, sweeps, extras -> run, report -> figures -> cli):

    spec       the study configs (both kinds; the folds and iters axes)
    records    one loader for both studies' raw JSON: the protocol's RunResult plus what the study adds
    selection  the two selection rules (validation views only)
    scenes     the scene, its folds and their validation copies
    sweeps     a stage's sweeps as the run loop's units
    extras     what a finished model's record gains: its between-frame metrics and the length study's diagnostics
    run        the one run loop
    report     tables, paired t-intervals, contrasts, goal verdicts (`show`)
    figures    `figure`
    fits       `fits`
    cli        `python -m experiments.study ...`
"""
