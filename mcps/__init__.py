"""anesthesia-mcps: closed-loop propofol anaesthesia as a medical cyber-physical system."""
__version__ = "0.1.0"
