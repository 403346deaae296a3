"""Networks: the common dense detect-and-describe shape, rord's compact and 90°-equivariant nets,
D2-Net's VGG16, and all weight loading (``rord.nets.weights``)."""
