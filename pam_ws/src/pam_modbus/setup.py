from setuptools import find_packages, setup

package_name = "pam_modbus"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="A Modbus TCP device backend (pymodbus) as a plugin, its register map, and the simulated joint served behind that map.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "pam_modbus_sim = pam_modbus.sim_server:main",
            "pam_modbus_bench = pam_modbus.bench:main",
        ],
        # plant_node -p backend:=modbus_tcp (pam_hardware.backends finds it by this entry point)
        "pam_ws.backends": [
            "modbus_tcp = pam_modbus.backend:ModbusTcpBackend",
        ],
    },
)
