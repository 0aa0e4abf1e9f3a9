"""Mining stage: route store, Markov model, segment energy, pedestrian density and flows."""
