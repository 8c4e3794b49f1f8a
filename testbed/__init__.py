"""ldt-testbed: V2X link and KPI emulation for LDT-assisted hybrid driving."""
__version__ = "0.1.0"
