"""The control side: force estimate, effect model, guidance, missions and the loop."""
