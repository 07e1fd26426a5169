"""Pure maths: arrays in, arrays out. No I/O, no asyncio, no topic names."""
