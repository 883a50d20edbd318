"""forcerig.rig: scenarios, orchestration, recording, analysis, the paper's rows, the CLI."""
