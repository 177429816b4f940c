"""The files between the steps: run log, model.json, gains.json, backups, and the one safe
reader and atomic writer every one of them uses."""
