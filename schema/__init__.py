"""The ground floor: the scenario model (files, validation, fault kinds) and the wire (the
only module that knows the bytes on the bus). It imports nothing else of the project."""
