"""Layer 1, field protocols (Modbus TCP, OPC UA): planned."""
