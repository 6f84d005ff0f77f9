"""Data: Cityscapes-layout video snippets (real or synthetic), the frame-index protocol, sliding windows."""
