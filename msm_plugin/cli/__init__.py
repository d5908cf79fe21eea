"""The package's command-line programs installed as console scripts (msm-segment)."""
