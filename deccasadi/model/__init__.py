"""The model: parameter registry and presets, body, plant, the DEC controller of Fig. 4,
stimuli and the effect library. Everything here is symbolic CasADi or plain numbers;
nothing runs a simulation."""
