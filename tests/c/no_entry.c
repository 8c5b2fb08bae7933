/* A shared library without the wmrun entry symbol. */
int not_a_plugin(int x) { return x + 1; }
