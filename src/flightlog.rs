//! The flight log every flight writes (state, observation, action, timing, mode, events).
