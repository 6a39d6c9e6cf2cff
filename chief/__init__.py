"""The chief of an IPE run: best-learner selection, beta by eq. (2), the guide, the learning curve."""
