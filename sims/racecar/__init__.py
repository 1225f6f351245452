"""2-D race car (gym CarRacing tracks, Box2D-like car re-derived in JAX) for OCCAM."""
from sims.racecar.system import NOMINAL_PARAMS, TEST_TRACK_SEEDS, RaceCar, SimState, make_system
from sims.racecar.track import Track, make_track, make_tracks, track_bank

__all__ = ["make_system", "RaceCar", "SimState", "Track", "make_track", "make_tracks", "track_bank",
           "NOMINAL_PARAMS", "TEST_TRACK_SEEDS"]
