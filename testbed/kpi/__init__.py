"""KPI conformance: requirement tables as data (``kpi/``), measurements from run folders, verdicts."""
