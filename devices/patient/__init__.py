"""Virtual patient: Schnider propofol PK with an effect site and a Hill BIS response."""
