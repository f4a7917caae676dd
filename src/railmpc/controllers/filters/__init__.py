"""The command filters of the EMPC controller, applied in order to the command its plan
reader made: the safe stop, the rate limit, the creep and the equalising padding. Each
file owns its filter's state."""
