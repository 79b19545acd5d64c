"""Virtual BIS monitor: samples the patient's BIS with noise, disturbances and signal quality."""
