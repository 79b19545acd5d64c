"""Session recorder and the tools on recordings: info, replay, audit, recover, view."""
