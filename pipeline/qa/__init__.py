"""Quality assurance: the HTML report, the summary across sessions, evaluation of a simulated
session against the simulator's reference values. It reads artifacts; it never imports the
engine's runner."""
