"""A decoder in the loop, as a BCI lab runs one, over the Lab Streaming Layer.

    neural.py    a synthetic "neural" outlet (the neural-replay generator's cosine-tuned Poisson
                 population, at 50-1,000 Hz), its cue stream, and a simulated user that follows
                 the task's markers
    decoder.py   a Kalman decoder fitted on the calibration block, then decoding online into an
                 LSL velocity stream
    demo.py      `tokensteer bci-demo`: the services with the lsl plugin reading that velocity
                 stream, and steered episodes

The three talk only LSL (stream names in `streams.py`), on loopback in one LSL session.
"""
