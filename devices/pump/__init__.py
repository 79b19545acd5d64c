"""Virtual syringe infusion pump: drug library limits, bolus, syringe, delivered volume."""
