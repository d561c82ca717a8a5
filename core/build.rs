fn main() {
    blendlab_build::link_libtorch();
}
