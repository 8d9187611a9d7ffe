"""Dataset converters: public labelled sets into the contract's dataset folder."""
