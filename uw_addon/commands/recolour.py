HELP = "Global grey-world recolouring of an object's texture images, in place"
NOT_BUILT = "tracked in issue #6"
