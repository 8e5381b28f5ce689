"""The synthesizer: global stage, loop-shaping NLP, polish, prefilter."""
