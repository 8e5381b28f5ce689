"""QFT templates and bounds on the Nichols chart."""
