"""Hardware-in-the-loop harness: process orchestration, scenarios, judging and reports."""
