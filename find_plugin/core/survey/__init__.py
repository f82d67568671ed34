"""What a survey computes, pure numpy/scipy like the rest of core.

- :mod:`.scan`: the coarse scan's path and cost, and its map;
- :mod:`.matched_filter`: the matched kernel and its compound-Poisson tail;
- :mod:`.peak_fit`: one peak (or a crowded few) fitted on the map;
- :mod:`.candidates`: the candidates on a coarse map (what loops.discover finds), a block of it
  at a time (:mod:`.tiles`, :mod:`.tiled_search`);
- :mod:`.lost_start`: the shell search for a lost start (driven by loops.lost_start);
- :mod:`.identity`: whether a lost-start search's hit is the own emitter (from the survey's
  own search outcomes and the list's density);
- :mod:`.drift`: the drift tracker (a Kalman filter on the offsets between listed and focused
  positions, with the list's common offset);
- :mod:`.pair_fit`: one emitter or two, the ring fit on the counts of a focused peak, and the
  members' check of a resolved pair; :mod:`.widths`: the lateral widths its prior learns;
- :mod:`.axial_profile`: one emitter along z or two at different depths (the axial height).
"""
