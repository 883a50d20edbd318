"""forcerig.controller: the paper's control laws, their theory, the controller process."""
