"""Step control: how far and how often the physics steps, and what one frame may cost.

    stepper       Stepper: substeps, watchdog, last-good recovery, in-place model changes
    autostep      choose_step: an accuracy / tolerance -> integrator, dt, substeps (the pilot)
    pilot         PilotRunner: the step choice on a worker thread, one at a time
    budget        the interactive work policy: what is scheduled, cut or refused
    frame_budget  FrameBudget: a frame's physics kept within its time budget

The stability estimate itself (critical_dt, SimulationDiverged) is the model's property and
stays in :mod:`tissue.physics.stability`, which the physics' own solvers use.
"""
