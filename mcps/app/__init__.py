"""The application on top of devices, controller and recorder: the command line, `mcps up`, the in-process
runner, figures, tuning, reports, the operator, the secured configuration and the audit."""
